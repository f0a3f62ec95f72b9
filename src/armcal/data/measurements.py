"""The in-memory measurement campaign: one pose a row, internal units (rad, mm).

:class:`Measurements` is what every calibrator consumes and what the virtual robot produces.
Reading, validating and writing files lives in :mod:`armcal.data`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the annotations only: importing this module stays free of pandas
    import pandas as pd

__all__ = ["Measurements", "DEFAULT_SESSION", "DEFAULT_TARGET", "label_array"]

DEFAULT_SESSION = "default"
DEFAULT_TARGET = "default"


def label_array(labels, n: int, default: str) -> np.ndarray:
    """(n,) object array of str: ``labels`` as text, or ``default`` on every row when None."""
    if labels is None:
        return np.full(n, default, dtype=object)
    return np.asarray(labels).astype(str).astype(object)


@dataclass
class Measurements:
    """A measurement campaign.

    Attributes:
        q: (N, 6) float64 joint angles in **rad**.
        position: (N, 3) float64 measured target position in **mm**, measurement (tracker) frame.
        rotation: (N, 3, 3) float64 measured target orientation ``R_meas`` (tracker frame), or
            None for a position-only campaign.
        session: (N,) str, the tracker placement of each row (one base frame each).
        target: (N,) str, the measured target of each row (one tool frame each).
        extra: the other columns of the input file, kept untouched (index 0..N-1).
        source: where the rows came from (a path or a description).
        meta: how the file was read (layout, units, orientation form); ``file_rows``: the
            1-based file row of each pose, where rows of the file were left out.
    """

    q: np.ndarray
    position: np.ndarray
    rotation: np.ndarray | None = None
    session: np.ndarray | None = None
    target: np.ndarray | None = None
    extra: pd.DataFrame | None = None
    source: str = "<memory>"
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.q = np.ascontiguousarray(self.q, dtype=np.float64)
        self.position = np.ascontiguousarray(self.position, dtype=np.float64)
        n = len(self.q)
        if self.rotation is not None:
            self.rotation = np.ascontiguousarray(self.rotation, dtype=np.float64)
        self.session = label_array(self.session, n, DEFAULT_SESSION)
        self.target = label_array(self.target, n, DEFAULT_TARGET)

    def __len__(self) -> int:
        return len(self.q)

    @property
    def n(self) -> int:
        return len(self.q)

    @property
    def has_orientation(self) -> bool:
        return self.rotation is not None

    @property
    def sessions(self) -> list[str]:
        """Distinct session names in order of first appearance."""
        return list(dict.fromkeys(self.session.tolist()))

    @property
    def targets(self) -> list[str]:
        """Distinct target names in order of first appearance."""
        return list(dict.fromkeys(self.target.tolist()))

    def subset(self, index) -> "Measurements":
        """Rows ``index`` (an integer array or a boolean mask) as a new campaign."""
        idx = np.asarray(index)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        return replace(
            self,
            q=self.q[idx],
            position=self.position[idx],
            rotation=None if self.rotation is None else self.rotation[idx],
            session=self.session[idx],
            target=self.target[idx],
            extra=None if self.extra is None else self.extra.iloc[idx].reset_index(drop=True),
            meta=self._meta_of(idx),
        )

    def _meta_of(self, idx: np.ndarray) -> dict:
        """``meta`` of the rows ``idx``: the file rows (``file_rows``) of those rows."""
        meta = dict(self.meta)
        if "file_rows" in meta:
            meta["file_rows"] = np.asarray(meta["file_rows"])[idx]
        return meta

    def file_row(self, i: int) -> int:
        """The 1-based row of the file that pose ``i`` came from (``i + 1`` unless rows were left out)."""
        rows = self.meta.get("file_rows")
        return int(rows[i]) if rows is not None else int(i) + 1

    def position_only(self) -> "Measurements":
        """The same rows without orientation."""
        return replace(self, rotation=None, meta=dict(self.meta))

    def split(self, fractions=(0.7, 0.15, 0.15), seed: int = 0) -> list["Measurements"]:
        """Seeded random split into parts of the given fractions (they must sum to 1)."""
        fr = np.asarray(fractions, dtype=float)
        if np.any(fr < 0) or abs(fr.sum() - 1.0) > 1e-9:
            raise ValueError(f"split fractions must be non-negative and sum to 1, found {tuple(fractions)}")
        perm = np.random.default_rng(seed).permutation(self.n)
        cuts = np.round(np.cumsum(fr)[:-1] * self.n).astype(int)
        return [self.subset(np.sort(p)) for p in np.split(perm, cuts)]
