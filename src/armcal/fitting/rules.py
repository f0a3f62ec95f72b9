"""The statistical rules the fit stages share: the one-sided Wilcoxon keep test and robust outliers.

A network branch, a joint-error model or a residual correction is kept only where it beats the
simpler model on paired per-pose errors it was not fitted on (:func:`significant`); rows far
from the rest (:func:`robust_outliers`) are left out of the learned stages. The reasons behind
the thresholds, with the campaigns that set them, are in ``docs/performance-notes.md``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MIN_VALIDATION_POSES", "KEEP_P_VALUE", "NETWORK_OUTLIER_SIGMA", "MAX_REJECTED_SHARE", "robust_outliers", "significant", "wilcoxon_greater",
           "pooled_groups_message", "refuse_many_outliers"]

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


MAX_REJECTED_SHARE = 0.05
"""A fit that rejects more than this share of its rows as outliers is refused (unless the user
accepts a poor fit): a tracker loses a reading now and then, not one in twenty; that many bad
rows are a station or a mount pooled under one label, or data of another arm."""


def _runs(rows: list[int]) -> str:
    """``8, 41–60, 120``: sorted rows as runs of consecutive rows."""
    out, start, prev = [], None, None
    for r in sorted(rows):
        if start is None:
            start = prev = r
        elif r == prev + 1:
            prev = r
        else:
            out.append(f"{start}–{prev}" if prev > start else f"{start}")
            start = prev = r
    if start is not None:
        out.append(f"{start}–{prev}" if prev > start else f"{start}")
    return ", ".join(out[:12]) + (" …" if len(out) > 12 else "")


def pooled_groups_message(data, robot) -> str | None:
    """The stations or mounts pooled under one label in ``data`` and the fix, or None where
    none is found (:func:`armcal.identification.groups.find_groups`)."""
    from armcal.identification.groups import describe_findings, find_groups

    found = find_groups(data, robot)
    if not found:
        return None
    kinds = {f.kind for f in found}
    fix = " and ".join(f"{'a session column' if k == 'station' else 'a target column'} (or import with --detect-{'sessions' if k == 'station' else 'targets'})" for k in sorted(kinds, reverse=True))
    return f"{data.source}: {describe_findings(found)}: label them with {fix}; no model kept (--accept-poor-fit keeps a model fitted as labelled)"


def refuse_many_outliers(data, robot, rejected: list, accept_poor_fit: bool) -> None:
    """Raise :class:`~armcal.errors.PoorFitError` where the fit rejected more than
    :data:`MAX_REJECTED_SHARE` of ``data``'s rows, naming the stations or mounts found, else the
    rejected rows as runs (the data file's rows); nothing where the user accepts a poor fit."""
    from armcal.errors import PoorFitError

    if accept_poor_fit or len(rejected) <= MAX_REJECTED_SHARE * data.n:
        return
    found = pooled_groups_message(data, robot)
    if found is not None:
        raise PoorFitError(found)
    rows = [data.file_row(int(i)) for i in rejected]
    raise PoorFitError(f"{data.source}: the fit rejects {len(rejected)} of {data.n} rows ({100 * len(rejected) / data.n:.1f} %, more than "
                       f"{100 * MAX_REJECTED_SHARE:g} %) as outliers: rows {_runs(rows)}; a run of rows is a stretch measured apart (another "
                       "tracker station or probe mount: label it), scattered rows bad readings or another arm's data; no model kept "
                       "(--accept-poor-fit keeps it)")
