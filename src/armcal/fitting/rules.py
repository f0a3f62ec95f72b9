"""The statistical rules the fit stages share: the one-sided Wilcoxon keep test and robust outliers.

A network branch, a joint-error model or a residual correction is kept only where it beats the
simpler model on paired per-pose errors it was not fitted on (:func:`significant`); rows far
from the rest (:func:`robust_outliers`) are left out of the learned stages. The reasons behind
the thresholds, with the campaigns that set them, are in ``docs/performance-notes.md``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MIN_VALIDATION_POSES", "KEEP_P_VALUE", "NETWORK_OUTLIER_SIGMA", "robust_outliers", "significant", "wilcoxon_greater"]

MIN_VALIDATION_POSES = 20
"""A network branch is kept on at least this many validation poses. Below ~20 pairs the
Wilcoxon test has almost no power (its smallest one-sided p-value is 2⁻ⁿ, and a few lucky poses
decide it), while the networks have thousands of weights."""
KEEP_P_VALUE = 0.01
"""One-sided Wilcoxon signed-rank level (skeleton errors greater than the networks'). Stricter than
0.05 because the costs are lopsided: a branch kept by chance makes the model worse than its
skeleton on new poses, one dropped by chance costs a few µm, and the gains of full campaigns
test at p far below 1e-6."""
NETWORK_OUTLIER_SIGMA = 8.0  # rows beyond this many robust (MAD) sigmas of the skeleton residual


def wilcoxon_greater(e_ref: np.ndarray, e_new: np.ndarray) -> float:
    """One-sided Wilcoxon signed-rank p-value that the paired errors ``e_ref`` exceed ``e_new``."""
    from scipy.stats import wilcoxon

    return float(wilcoxon(e_ref, e_new, alternative="greater").pvalue) if len(e_ref) and np.any(e_ref != e_new) else 1.0


def significant(e_ref: np.ndarray, e_new: np.ndarray) -> bool:
    """``e_new`` (per-pose errors) is significantly lower than ``e_ref`` on enough poses."""
    return len(e_ref) >= MIN_VALIDATION_POSES and wilcoxon_greater(e_ref, e_new) < KEEP_P_VALUE


def robust_outliers(e: np.ndarray, sigma: float = NETWORK_OUTLIER_SIGMA) -> np.ndarray:
    """Mask of the errors ``e`` (N,) beyond ``sigma`` robust sigmas (1.4826 · MAD) of their median."""
    e = np.asarray(e, dtype=np.float64)
    if len(e) == 0:
        return np.zeros(0, dtype=bool)
    med = np.median(e)
    mad = 1.4826 * np.median(np.abs(e - med))
    return (e - med) > sigma * mad if mad > 0 else np.zeros(len(e), dtype=bool)
