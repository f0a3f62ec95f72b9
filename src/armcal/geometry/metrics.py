"""The paper's accuracy metrics (eq. 8, 9): per-pose position and orientation errors and their summary.

``ε_p = ‖P_meas − P_pred‖`` in **mm**, ``ε_r = ‖Log(R_meas · R_predᵀ)‖`` in **degrees**, each
summarised as mean (= MAE), RMSE, max, std and p95.
"""

from __future__ import annotations

import numpy as np
import torch

from armcal.geometry.rotations import rotation_error

__all__ = ["position_errors", "orientation_errors", "summarize", "error_report", "reduction_percent"]


def position_errors(P_meas, P_pred) -> np.ndarray:
    """(N,) Euclidean position errors in mm."""
    return np.linalg.norm(np.asarray(P_meas, dtype=np.float64) - np.asarray(P_pred, dtype=np.float64), axis=-1)


def orientation_errors(R_meas, R_pred) -> np.ndarray:
    """(N,) rotation angle of ``R_meas · R_predᵀ`` in **degrees**."""
    Rm = torch.as_tensor(np.asarray(R_meas, dtype=np.float64))
    Rp = torch.as_tensor(np.asarray(R_pred, dtype=np.float64))
    return np.degrees(torch.linalg.vector_norm(rotation_error(Rm, Rp), dim=-1).numpy())


def summarize(errors) -> dict:
    """``{mean, rmse, max, std, p95}`` of non-negative errors (same unit as the input)."""
    e = np.asarray(errors, dtype=np.float64)
    if e.size == 0:
        raise ValueError("no errors to summarise: the evaluation set is empty")
    return {
        "mean": float(e.mean()),
        "rmse": float(np.sqrt(np.mean(e * e))),
        "max": float(e.max()),
        "std": float(e.std()),
        "p95": float(np.percentile(e, 95)),
    }


def error_report(P_meas, R_meas, P_pred, R_pred) -> dict:
    """``{"n", "position_mm": {...}, "orientation_deg": {...} or None}`` — the evaluate JSON."""
    ep = position_errors(P_meas, P_pred)
    rep = {"n": int(len(ep)), "position_mm": summarize(ep), "orientation_deg": None}
    if R_meas is not None and R_pred is not None:
        rep["orientation_deg"] = summarize(orientation_errors(R_meas, R_pred))
    return rep


def reduction_percent(before: float, after: float) -> float:
    """How much of ``before`` an error level ``after`` removed, in percent."""
    return float(100.0 * (1.0 - after / before)) if before > 0 else float("nan")
