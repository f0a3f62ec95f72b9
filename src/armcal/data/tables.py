"""Measurement, joint and pose tables: reading into internal units, and writing.

The native armcal format (see ``docs/data-format.md``) is a table with one pose a row:
``q1 … qN`` joint values (one per joint: angles in degrees unless ``joint_units="rad"``, a
prismatic joint's length in **mm**), ``x, y, z`` in **mm**, an
optional orientation as a quaternion ``qw, qx, qy, qz`` (**w first**) or a row-major rotation
matrix ``r11 … r33``, and optional ``session`` / ``target`` columns. Other layouts are read
through a *layout* TOML (:mod:`armcal.data.layout`) that maps their columns, units and
orientation form onto these quantities.

Files are CSV (``.csv``, ``.txt``) or Parquet (``.parquet``, ``.pq``), chosen by extension.
Everything read comes out in internal units (rad, mm) as a
:class:`armcal.data.measurements.Measurements`. A file that cannot be used raises
:class:`armcal.errors.DataError` with a one-line reason; data that look wrong but can be used
give a :class:`armcal.data.checks.DataWarning`. Outputs are written atomically.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from armcal._io import atomic_path
from armcal.data import _columns as col
from armcal.data.checks import DataWarning
from dataclasses import replace

from armcal.data.layout import POSITION_COLUMNS, QUAT_COLUMNS, Layout, joint_columns, load_layout
from armcal.data.measurements import Measurements
from armcal.errors import DataError
from armcal.geometry.rotations import matrix_to_quat

__all__ = [
    "read_measurements",
    "read_joint_file",
    "write_measurements",
    "write_poses",
    "write_table",
]


# --------------------------------------------------------------------------- readers


def _open_table(path: Path, joint_units: str, layout) -> tuple[Layout, str, pd.DataFrame, str]:
    """The layout, the joint units in force, the raw table and its decimal mark; a native file
    has the joint columns q1…qN (when it has any), which become the layout's joints."""
    lay = load_layout(layout)
    units = col.check_joint_units(joint_units) if lay.joint_units is None else lay.joint_units
    df, decimal = col.read_raw(path, lay, lay.columns_read_as_text())
    if lay.native:
        lay = replace(lay, joints=col.check_native_joints(df, path))
    return lay, units, df, decimal


def _check_count(lay: Layout, path: Path, n_joints: int | None) -> None:
    """One line where the file's joint columns do not match the robot's joints."""
    if n_joints is not None and len(lay.joints) != n_joints:
        raise DataError(f"{path}: the file has {len(lay.joints)} joint columns ({', '.join(lay.joints)}) but the robot has {n_joints} joints; "
                        "give one joint column per joint (q1…qN), or pass the robot the file was measured on")


def _joint_kinds(robot) -> tuple[int | None, tuple | None]:
    """``(joint count, prismatic flags)`` of a robot (anything with ``n_joints`` and ``prismatic``), or (None, None)."""
    if robot is None:
        return None, None
    return robot.n_joints, robot.prismatic


def read_measurements(path: str | Path, *, joint_units: str = "deg", layout: str | Path | Layout | None = None, missing: str = "error", robot=None) -> Measurements:
    """Read a measurement campaign (CSV or Parquet) into internal units.

    Args:
        path: ``.csv`` / ``.txt`` (CSV) or ``.parquet`` / ``.pq`` file, one pose a row.
        joint_units: ``"deg"`` (default) or ``"rad"``: the unit of the joint columns, unless the
            layout declares its own.
        layout: None for the native armcal format, a built-in layout name (see
            :func:`armcal.data.layout.builtin_layouts`) or the path of a layout TOML.
        missing: ``"error"`` (default): an empty cell in a joint, position or orientation column
            raises, naming it; ``"skip"``: rows with such a cell (a reading the tracker lost) are
            left out, with a warning that names them. Messages keep counting the file's rows, and
            ``meta["file_rows"]`` holds the 1-based file row of each pose kept.
        robot: the :class:`~armcal.model.robot.Robot` the file was measured on, or None: its
            joint count is checked against the file's joint columns, and its prismatic joints'
            columns are read as mm (without it every joint column is an angle).
    Returns:
        :class:`Measurements` with q in rad, position in mm, rotation (N, 3, 3) or None.
    Raises:
        DataError: the file cannot be used (the message names the column and 1-based data row).
    Warns:
        DataWarning: joints that look like radians while degrees are declared (or the reverse),
        positions that look like metres.
    """
    path = Path(path)
    lay, units, df, decimal = _open_table(path, joint_units, layout)
    if lay.tracker_only:
        raise DataError(f"{path}: layout {lay.name} describes a tracker's export, which has no joint columns; pair it with the robot's joint log "
                        "through `armcal import MANIFEST` (armcal.data.importer), see docs/data-format.md")
    n_joints, prismatic = _joint_kinds(robot)
    if lay.native:
        col.require_columns(df, lay.joints + POSITION_COLUMNS, path, "joints q1…qN and position x, y, z in mm")
        form, ocols = col.native_orientation(df, path)
        session, target = col.native_label_columns(df)
    else:
        form, ocols = lay.orientation, lay.orientation_columns
        session, target = lay.session, lay.target
        rest = list(lay.joints) + list(lay.position) + [c for c in (session, target) if c]
        if form != "none" and not any(c in df.columns for c in ocols) and all(c in df.columns for c in rest):  # the same kind of file, measured without orientation
            warnings.warn(DataWarning(f"{path}: none of the orientation columns of layout {lay.name} ({', '.join(ocols)}) is in the file; "
                                      "read as position-only measurements"), stacklevel=2)
            form, ocols = "none", ()
    used = list(lay.joints) + list(lay.position) + list(ocols) + [c for c in (session, target) if c]
    if not lay.native:
        col.require_columns(df, used, path, f"layout {lay.name}", layout=lay)
    if form != "none" and col.all_empty(df, ocols):  # the columns are there, but nothing was measured in them
        warnings.warn(DataWarning(f"{path}: the orientation columns ({', '.join(ocols)}) are empty in every row; read as position-only measurements"), stacklevel=2)
        form = "none"
    _check_count(lay, path, n_joints)
    df, kept = _skip_missing(df, list(lay.joints) + list(lay.position) + list(ocols), path, missing)
    q = col.joints_to_rad(col.numeric_columns(df, lay.joints, path, decimal, skippable=True), units, path, lay, prismatic)
    position = col.position_to_mm(col.numeric_columns(df, lay.position, path, decimal, skippable=True), lay.position_units, path)
    rotation = col.read_rotations(df, lay, form, ocols, path, decimal, skippable=True)
    meta = {"file_rows": kept} if kept is not None else {}
    return Measurements(
        q=q,
        position=position,
        rotation=rotation,
        session=col.column_labels(df, session, path),
        target=col.column_labels(df, target, path),
        extra=_extra(df, lay, used, path, decimal),
        source=str(path),
        meta={"layout": lay.name, "native": lay.native, "joint_units": units, "orientation": form, "quat_order": lay.quat_order, "euler_sequence": lay.euler_sequence, "euler_units": lay.euler_units, **meta},
    )


MISSING = ("error", "skip")


def _extra(df: pd.DataFrame, lay: Layout, used: list[str], path: Path, decimal: str) -> pd.DataFrame:
    """The columns beside the pose: the layout's kept ones under armcal's names (``u95_mm``,
    ``time``, …) first, then the file's others as they are."""
    kept = col.kept_columns(df, lay, path, decimal)
    rest = col.extra_columns(df, used + [c for _, c in lay.kept_columns()])
    return pd.concat([kept, rest], axis=1) if len(kept.columns) else rest


def _skip_missing(df: pd.DataFrame, cols: list[str], path: Path, missing: str) -> tuple[pd.DataFrame, np.ndarray | None]:
    """``df`` without the rows that have an empty cell in ``cols`` where ``missing`` is
    ``"skip"`` (their index, the file's row numbers, kept), and the 1-based file rows of those
    kept (None where none was left out)."""
    if missing not in MISSING:
        raise DataError(f"missing: expected one of {', '.join(MISSING)}, found {missing!r}")
    if missing == "error":
        return df, None
    gone = col.empty_cells(df, cols)
    if not gone.any():
        return df, None
    if gone.all():
        raise DataError(f"{path}: every row has an empty cell in its joint, position or orientation columns; nothing is left to read")
    rows = np.flatnonzero(gone) + 1
    shown = ", ".join(map(str, rows[:20])) + (" …" if rows.size > 20 else "")
    warnings.warn(DataWarning(f"{path}: {rows.size} of {len(df)} rows have an empty measurement cell and are left out (rows {shown})"), stacklevel=3)
    kept = df.loc[~gone]
    return kept, kept.index.to_numpy() + 1


def read_joint_file(path: str | Path, *, joint_units: str = "deg", layout: str | Path | Layout | None = None, robot=None) -> tuple[np.ndarray, pd.DataFrame]:
    """Read a joint-space program: the joint columns (``q1…qN`` natively) are required.

    ``robot``: as for :func:`read_measurements` (joint count checked, prismatic columns in mm).

    Returns:
        ``(q, other)``: (N, n) float64 joints in internal units (rad; mm for a prismatic joint)
        and a DataFrame of the other columns.
    """
    path = Path(path)
    lay, units, df, decimal = _open_table(path, joint_units, layout)
    col.require_columns(df, lay.joints, path, "joint angles" + (" q1…qN" if lay.native else f" of layout {lay.name}"), layout=lay)
    n_joints, prismatic = _joint_kinds(robot)
    _check_count(lay, path, n_joints)
    q = col.joints_to_rad(col.numeric_columns(df, lay.joints, path, decimal), units, path, lay, prismatic)
    return q, col.extra_columns(df, lay.joints)


# --------------------------------------------------------------------------- writers


def write_table(df: pd.DataFrame, path: str | Path) -> None:
    """Write ``df`` atomically as CSV (``.csv``, ``.txt``; comma, decimal point) or Parquet
    (``.parquet``, ``.pq``), without the index; a failure leaves no file behind."""
    path = Path(path)
    kind = col.file_kind(path)
    if kind == "sheet":
        raise DataError(f"{path}: armcal reads spreadsheets but writes tables as .csv or .parquet; give the output one of those extensions")
    with atomic_path(path) as tmp:
        if kind == "csv":
            df.to_csv(tmp, index=False)
        else:
            df.to_parquet(tmp, index=False)


def _numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _pose_columns(P, R) -> dict:
    P = _numpy(P)
    if P.ndim != 2 or P.shape[1] != 3:
        raise DataError(f"positions must have shape (N, 3) in mm, found {P.shape}")
    cols = {"x": P[:, 0], "y": P[:, 1], "z": P[:, 2]}
    if R is not None:
        R = _numpy(R)
        if R.shape != (len(P), 3, 3):
            raise DataError(f"rotations must have shape ({len(P)}, 3, 3) to match the positions, found {R.shape}")
        quat = matrix_to_quat(torch.as_tensor(R)).numpy()
        cols.update({k: quat[:, i] for i, k in enumerate(QUAT_COLUMNS)})
    return cols


def _join(front: pd.DataFrame | None, cols: dict, back: pd.DataFrame | None) -> pd.DataFrame:
    n = len(next(iter(cols.values())))
    parts = []
    for extra, where in ((front, "before"), (back, "after")):
        if extra is None:
            continue
        if len(extra) != n:
            raise DataError(f"extra columns have {len(extra)} rows but there are {n} poses")
        clash = [c for c in extra.columns if c in cols]
        if clash:
            raise DataError(f"extra column(s) {', '.join(map(str, clash))} clash with armcal's own columns; rename them")
    if front is not None:
        parts.append(front.reset_index(drop=True))
    parts.append(pd.DataFrame(cols))
    if back is not None:
        parts.append(back.reset_index(drop=True))
    return pd.concat(parts, axis=1)


def write_measurements(meas: Measurements, path: str | Path, joint_units: str = "deg", prismatic=None) -> None:
    """Write a campaign in the native format (CSV or Parquet by extension), atomically.

    Columns: ``q1…qN`` (``joint_units``, degrees by default; the columns of the joints that
    ``prismatic`` (None or one bool per joint) marks in mm), ``x, y, z`` (mm), ``qw, qx, qy,
    qz`` (w first, ``w ≥ 0``) when the campaign has orientation, ``session``, ``target``, then
    the extra columns. Reading the file back with the same ``joint_units`` gives the same
    joints (degrees written as the shortest decimal that reads back to the same radians, where
    one does: a value read from a file is written as it was) and the same poses to 1e-9.
    """
    units = col.check_joint_units(joint_units)
    q = col.joints_to_file(meas.q, units, prismatic)
    cols = {c: q[:, i] for i, c in enumerate(joint_columns(q.shape[1]))}
    cols.update(_pose_columns(meas.position, meas.rotation))
    cols["session"] = np.asarray(meas.session, dtype=object)
    cols["target"] = np.asarray(meas.target, dtype=object)
    write_table(_join(None, cols, meas.extra), path)


def write_poses(path: str | Path, P, R=None, extra: pd.DataFrame | None = None, after: pd.DataFrame | None = None) -> None:
    """Write poses atomically (CSV or Parquet by extension): the ``extra`` columns first, then
    ``x, y, z`` (mm) and, when ``R`` is given, ``qw, qx, qy, qz`` (w first, ``w ≥ 0``), then the
    ``after`` columns (e.g. the model's 95 % radii ``pos_r95_mm``, ``rot_r95_deg``).

    Args:
        P: (N, 3) positions in mm.
        R: (N, 3, 3) rotation matrices, or None.
        extra: optional DataFrame of N rows written in front (e.g. the input's joints).
    """
    write_table(_join(extra, _pose_columns(P, R), after), path)
