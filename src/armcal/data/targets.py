"""Desired poses (e.g. for ``armcal compensate``): the :class:`Targets` container and its reader.

A target file is in the native format (``docs/data-format.md``): ``x, y, z`` in **mm**
required; an optional orientation as ``qw, qx, qy, qz`` (**w first**) or ``r11 … r33``;
optional start joints ``q1 … q6``; optional ``session``, ``target`` and ``configuration``
columns (the arm configuration of each row, e.g. ``righty,epositive,wpositive``, see
:mod:`armcal.model.configuration`). Other layouts are read through a layout TOML
(:mod:`armcal.data.layout`, ``layout=`` / ``--layout``), as for measurements: its position and
orientation columns are required, its joint columns optional (start joints when present).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from armcal.data import _columns as col
from armcal.data.layout import POSITION_COLUMNS, Layout, load_layout
from armcal.data.measurements import DEFAULT_SESSION, DEFAULT_TARGET, label_array

__all__ = ["Targets", "read_target_file"]


@dataclass
class Targets:
    """Desired poses, e.g. for ``armcal compensate``.

    Attributes:
        position: (N, 3) float64 desired target position in **mm**.
        rotation: (N, 3, 3) float64 desired orientation, or None (position only).
        q: (N, 6) float64 start joint angles in **rad** (e.g. the nominal IK seed), or None.
        session, target: (N,) str, which base frame and tool frame each row refers to.
        configuration: (N,) str arm configuration wanted per row (``""``: any), or None.
        extra: the other columns of the file.
        source: where the rows came from.
    """

    position: np.ndarray
    rotation: np.ndarray | None = None
    q: np.ndarray | None = None
    session: np.ndarray | None = None
    target: np.ndarray | None = None
    configuration: np.ndarray | None = None
    extra: pd.DataFrame | None = None
    source: str = "<memory>"
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.position = np.ascontiguousarray(self.position, dtype=np.float64)
        n = len(self.position)
        if self.rotation is not None:
            self.rotation = np.ascontiguousarray(self.rotation, dtype=np.float64)
        if self.q is not None:
            self.q = np.ascontiguousarray(self.q, dtype=np.float64)
        self.session = label_array(self.session, n, DEFAULT_SESSION)
        self.target = label_array(self.target, n, DEFAULT_TARGET)
        if self.configuration is not None:
            self.configuration = label_array(self.configuration, n, "")

    def __len__(self) -> int:
        return len(self.position)


CONFIGURATION_COLUMN = "configuration"


def _configuration_column(df: pd.DataFrame) -> np.ndarray | None:
    """(N,) configuration text per row ("" where empty), or None without the column."""
    if CONFIGURATION_COLUMN not in df.columns:
        return None
    return df[CONFIGURATION_COLUMN].fillna("").astype(str).str.strip().to_numpy(dtype=object)


def read_target_file(path: str | Path, *, joint_units: str = "deg", layout: str | Path | Layout | None = None, robot=None) -> Targets:
    """Read desired poses (CSV or Parquet).

    Args:
        path: the target file.
        joint_units: unit of the start joints (``"deg"`` default, or ``"rad"``) unless the layout
            declares its own.
        layout: None for the native format (``x, y, z`` mm required; optional orientation
            ``qw, qx, qy, qz`` w first or ``r11 … r33``; optional start joints ``q1…q6``; optional
            ``session``, ``target`` and ``configuration`` columns), a built-in layout name or a
            layout TOML (its position and orientation columns required, joints optional).
        robot: the arm (its ``prismatic`` flags): a prismatic joint's start value is read in mm.
    Returns:
        :class:`Targets` (positions mm, rotations, start joints rad).
    """
    path = Path(path)
    lay = load_layout(layout)
    units = col.check_joint_units(joint_units) if lay.joint_units is None else lay.joint_units
    df, decimal = col.read_raw(path, lay, lay.columns_read_as_text() | {CONFIGURATION_COLUMN})
    if lay.native:
        col.require_columns(df, POSITION_COLUMNS, path, "target position x, y, z in mm")
        form, ocols = col.native_orientation(df, path)
        session, target = col.native_label_columns(df)
        native_joints = col.check_native_joints(df, path)
        jcols = list(native_joints) if any(re.fullmatch(r"q\d+", str(c)) for c in df.columns) else []
    else:
        form, ocols = lay.orientation, lay.orientation_columns
        session, target = lay.session, lay.target
        col.require_columns(df, list(lay.position) + list(ocols) + [c for c in (session, target) if c], path, f"layout {lay.name}", layout=lay)
        jcols = list(lay.joints) if all(c in df.columns for c in lay.joints) else []
    position = col.position_to_mm(col.numeric_columns(df, lay.position, path, decimal), lay.position_units, path)
    rotation = col.read_rotations(df, lay, form, ocols, path, decimal)
    prismatic = None if robot is None or not jcols or len(jcols) != robot.n_joints else robot.prismatic
    q = col.joints_to_rad(col.numeric_columns(df, jcols, path, decimal), units, path, lay, prismatic) if jcols else None
    configuration = _configuration_column(df)
    used = list(lay.position) + list(ocols) + jcols + [c for c in (session, target) if c] + ([CONFIGURATION_COLUMN] if configuration is not None else [])
    return Targets(
        position=position,
        rotation=rotation,
        q=q,
        session=col.column_labels(df, session, path),
        target=col.column_labels(df, target, path),
        configuration=configuration,
        extra=col.extra_columns(df, used),
        source=str(path),
        meta={"layout": lay.name, "joint_units": units, "orientation": form},
    )
