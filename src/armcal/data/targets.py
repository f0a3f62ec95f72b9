"""Desired poses (e.g. for ``armcal compensate``): the :class:`Targets` container and its reader.

A target file is in the native format (``docs/data-format.md``): ``x, y, z`` in **mm**
required; an optional orientation as ``qw, qx, qy, qz`` (**w first**) or ``r11 … r33``;
optional start joints ``q1 … q6``; optional ``session`` and ``target`` columns.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from armcal.data import _columns as col
from armcal.data.layout import JOINT_COLUMNS, NATIVE_LAYOUT, POSITION_COLUMNS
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
        extra: the other columns of the file.
        source: where the rows came from.
    """

    position: np.ndarray
    rotation: np.ndarray | None = None
    q: np.ndarray | None = None
    session: np.ndarray | None = None
    target: np.ndarray | None = None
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

    def __len__(self) -> int:
        return len(self.position)


def read_target_file(path: str | Path, *, joint_units: str = "deg") -> Targets:
    """Read desired poses in the native format: ``x, y, z`` (mm) required; optional orientation
    (``qw, qx, qy, qz`` w first, or ``r11 … r33``), optional start joints ``q1…q6`` (degrees
    unless ``joint_units="rad"``), optional ``session`` and ``target`` columns."""
    path = Path(path)
    units = col.check_joint_units(joint_units)
    df, decimal = col.read_raw(path, NATIVE_LAYOUT, NATIVE_LAYOUT.columns_read_as_text())
    col.require_columns(df, POSITION_COLUMNS, path, "target position x, y, z in mm")
    position = col.position_to_mm(col.numeric_columns(df, POSITION_COLUMNS, path, decimal), "mm", path)
    form, ocols = col.native_orientation(df, path)
    rotation = col.read_rotations(df, NATIVE_LAYOUT, form, ocols, path, decimal)
    qcols = [c for c in df.columns if re.fullmatch(r"q\d+", str(c))]
    q = None
    if qcols:
        col.check_native_joints(df, path)
        q = col.joints_to_rad(col.numeric_columns(df, JOINT_COLUMNS, path, decimal), units, path)
    session, target = col.native_label_columns(df)
    used = list(POSITION_COLUMNS) + list(ocols) + (list(JOINT_COLUMNS) if q is not None else []) + [c for c in (session, target) if c]
    return Targets(
        position=position,
        rotation=rotation,
        q=q,
        session=col.column_labels(df, session, path),
        target=col.column_labels(df, target, path),
        extra=col.extra_columns(df, used),
        source=str(path),
        meta={"joint_units": units, "orientation": form},
    )
