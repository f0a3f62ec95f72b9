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

__all__ = ["Measurements", "DEFAULT_SESSION", "DEFAULT_TARGET", "POSE_TOL", "label_array", "pose_folds", "pose_groups", "split_rows"]

DEFAULT_SESSION = "default"
DEFAULT_TARGET = "default"
POSE_TOL = 1e-4
"""Rows whose joints (or joint features) all agree within this (rad, 0.006°) are one pose
measured more than once: a repeated command read back from the encoders differs by less."""


def pose_groups(x, tol: float = POSE_TOL) -> np.ndarray:
    """(N,) the pose of each row of ``x`` (N, F): rows whose values all agree within ``tol``
    (chained) share one id; ids count 0, 1, … in order of first appearance, so they are
    ``arange(N)`` where no row repeats another."""
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    n = len(x)
    if n < 2:
        return np.arange(n)
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(x).query_pairs(tol, p=np.inf, output_type="ndarray")
    if not len(pairs):
        return np.arange(n)
    _, label = connected_components(coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)), directed=False)
    _, first, inverse = np.unique(label, return_index=True, return_inverse=True)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[inverse]


def _pose_order(groups: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A seeded random order of the rows that keeps each pose's rows together:
    ``rng.permutation(N)`` itself where no row repeats another (the order armcal always drew),
    else the poses in the order of ``rng.permutation(poses)``, each pose's rows in file order."""
    n = len(groups)
    poses = int(groups.max()) + 1 if n else 0
    if poses == n:
        return rng.permutation(n)
    rank = np.empty(poses, dtype=np.int64)
    rank[rng.permutation(poses)] = np.arange(poses)
    return np.argsort(rank[groups], kind="stable")


def split_rows(q, fractions, seed: int) -> list[np.ndarray]:
    """Row indices (each sorted) of the parts of a seeded random split of the rows of joints ``q``
    (N, n) in ``fractions`` (summing to 1), every pose's rows in one part: the cuts fall on the
    pose boundaries nearest to the fractions (exactly at them where no row repeats another)."""
    fr = np.asarray(fractions, dtype=float)
    if np.any(fr < 0) or abs(fr.sum() - 1.0) > 1e-9:
        raise ValueError(f"split fractions must be non-negative and sum to 1, found {tuple(fractions)}")
    groups = pose_groups(q)
    n = len(groups)
    order = _pose_order(groups, np.random.default_rng(seed))
    cuts = np.round(np.cumsum(fr)[:-1] * n).astype(int)
    if n and int(groups.max()) + 1 < n:
        g = groups[order]
        bounds = np.flatnonzero(np.r_[True, g[1:] != g[:-1], True])  # where each pose's rows start, and the end
        cuts = bounds[np.abs(bounds[None, :] - cuts[:, None]).argmin(axis=1)]
    return [np.sort(p) for p in np.split(order, cuts)]


def pose_folds(x, k: int, seed: int) -> np.ndarray:
    """(N,) the fold (0 … k−1) of each row of ``x`` (joints or joint features, (N, F)) in a seeded
    K-fold assignment that puts every pose's rows in one fold: ``permutation(N) % k`` where no
    row repeats another (the folds armcal always drew)."""
    groups = pose_groups(x)
    return np.random.default_rng(seed).permutation(int(groups.max()) + 1 if len(groups) else 0)[groups] % k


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
        """Seeded random split into parts of the given fractions (they must sum to 1), every
        pose's rows (a pose measured more than once: :func:`pose_groups`) in one part, so that
        no part holds out a repeat of another's pose (:func:`split_rows`)."""
        return [self.subset(p) for p in split_rows(self.q, fractions, seed)]
