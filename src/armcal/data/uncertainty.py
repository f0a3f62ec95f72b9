"""Per-point measurement uncertainty: the native columns that carry it and the per-row σ they give.

A campaign may carry, per row, how well the tracker measured that point (a Leica export's
``U(95)``, a probe far off axis, a long line of sight). The native format accepts **one** of:

* ``u95_mm`` — the tracker's 95 % expanded uncertainty of the point (mm): the radius of the
  sphere that holds the true point with 95 % probability, read as an isotropic 3-D Gaussian, so
  ``σ = u95 / U95_PER_SIGMA`` per axis with ``U95_PER_SIGMA = √χ²₃(0.95) = 2.7955``.
* ``sigma_mm`` — the per-axis standard deviation σ of the point itself (mm).

Only the *relative* σ of the rows is used downstream (identification weights normalised to a
mean square of 1, the GPs' noise shape under a fitted level), so the factor between ``u95`` and σ
cancels out of every fit: a vendor that means a 2-D or per-axis 95 % (2.4477, 1.96) gives the
same model. The σ is a **position** uncertainty; orientation rows keep their weighting.

Units: mm.
"""

from __future__ import annotations

import math

import numpy as np

from armcal.errors import DataError

__all__ = ["U95_COLUMN", "SIGMA_COLUMN", "UNCERTAINTY_COLUMNS", "U95_PER_SIGMA", "point_sigma_mm", "uncertainty_column", "without_uncertainty", "relative_weights"]

U95_COLUMN = "u95_mm"
SIGMA_COLUMN = "sigma_mm"
UNCERTAINTY_COLUMNS = (U95_COLUMN, SIGMA_COLUMN)
U95_PER_SIGMA = math.sqrt(7.814727903251178)  # √ of the chi-square (3 dof) 95 % quantile: 2.7955


def uncertainty_column(meas) -> str | None:
    """The per-point uncertainty column of a campaign (``u95_mm`` or ``sigma_mm``), or None.
    DataError when it carries both (say which one to keep)."""
    extra = getattr(meas, "extra", None)
    if extra is None:
        return None
    have = [c for c in UNCERTAINTY_COLUMNS if c in extra.columns]
    if len(have) > 1:
        raise DataError(f"{meas.source}: both {U95_COLUMN} and {SIGMA_COLUMN} columns are given; keep one per-point uncertainty column")
    return have[0] if have else None


def point_sigma_mm(meas) -> np.ndarray | None:
    """(N,) per-axis σ (mm) of each row's measured position, from its ``u95_mm`` or ``sigma_mm``
    column, or None when the campaign carries neither.

    Raises:
        DataError: a cell that is empty, not a number, zero or negative (naming the file row).
    """
    col = uncertainty_column(meas)
    if col is None:
        return None
    import pandas as pd

    v = pd.to_numeric(meas.extra[col], errors="coerce").to_numpy(dtype=np.float64)
    bad = ~(np.isfinite(v) & (v > 0))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DataError(f"{meas.source}: row {meas.file_row(i)}: {col} is {meas.extra[col].iloc[i]!r}; expected a positive number of mm "
                        f"(the point's {'95 % expanded uncertainty' if col == U95_COLUMN else 'standard deviation'}); {int(bad.sum())} row(s) affected "
                        "(fix them, or calibrate with --ignore-uncertainty)")
    return v / U95_PER_SIGMA if col == U95_COLUMN else v


def relative_weights(sigma: np.ndarray) -> np.ndarray:
    """(N,) weights ``σ_ref / σ_i`` with ``σ_ref = (mean σ⁻²)^(−½)``: their mean square is 1, so a
    weighted residual stays in mm at the campaign's typical noise (the outlier and poor-fit rules
    keep their meaning)."""
    s = np.asarray(sigma, dtype=np.float64)
    return 1.0 / (s * np.sqrt(np.mean(1.0 / s**2)))


def without_uncertainty(meas):
    """The campaign without its per-point uncertainty column (the same object when it has none)."""
    col = uncertainty_column(meas)
    if col is None:
        return meas
    from dataclasses import replace

    return replace(meas, extra=meas.extra.drop(columns=[col]), meta=dict(meas.meta))
