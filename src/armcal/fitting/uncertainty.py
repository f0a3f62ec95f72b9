"""The uncertainty stage of a non-gp method (:func:`fit_uncertainty`), and the radii outside the
fit poses' joint region that every uncertainty model shares (:func:`outside_entry`,
:func:`outside_radii`).

The uncertainty model is a :class:`~armcal.learning.gp.ResidualGP` on the final model's
base-frame residuals on poses it did not train on — the validation split where networks were
kept; every inlier pose for the geometric models and a skeleton identified on every pose, whose
few parameters leave their residuals nearly honest. Only its variance is used (its mean is not
applied); its radius grows away from those poses. What the fits cost is in
``docs/performance-notes.md``.
"""

from __future__ import annotations

import numpy as np
import torch

from armcal.data.measurements import Measurements
from armcal.data.uncertainty import point_sigma_mm
from armcal.errors import ArmcalError
from armcal.fitting.forward import Predictor
from armcal.fitting.spec import FitSpec
from armcal.fitting.state import ModelFit, UncertaintyFit
from armcal.geometry.metrics import orientation_errors
from armcal.learning.encoding import learning_joints
from armcal.learning.forward import JointRegion
from armcal.learning.gp import ResidualGP

__all__ = ["UNCERTAINTY_GP", "UNCERTAINTY_MAX_POSES", "UNCERTAINTY_MIN_POSES", "fit_uncertainty", "new_gp", "outside_entry", "outside_radii"]

UNCERTAINTY_MAX_POSES = 500
"""The uncertainty model of a non-gp method is fitted on at most this many (seeded, random) honest
poses: its cost grows as n³."""
UNCERTAINTY_GP = {"max_exact": 200, "max_iter": 50}
"""ResidualGP settings of the uncertainty model (``gp=`` overrides them): hyper-parameters on a
seeded subset of 200 poses by 50 L-BFGS iterations, the posterior and its K-fold calibration on
all poses."""
UNCERTAINTY_MIN_POSES = 20  # fewer honest poses give no uncertainty model (its K-fold calibration needs some)


def new_gp(spec: FitSpec, defaults: dict | None = None) -> ResidualGP:
    """A new :class:`ResidualGP` with ``defaults``, the user's settings (``gp=``) and the fit's seed."""
    settings = dict(defaults or {}) | dict(spec.gp or {})
    settings.setdefault("seed", int(spec.seed))
    try:
        return ResidualGP(**settings)
    except TypeError as exc:
        raise ArmcalError(f"gp settings: {exc}") from None


def inlier_rows(n: int, rejected: list) -> np.ndarray:
    """The rows 0 … n−1 that are not in ``rejected`` (sorted)."""
    out = set(rejected or [])
    return np.array([i for i in range(n) if i not in out], dtype=int)


def outside_entry(predictor: Predictor, q_seen: np.ndarray, part: Measurements, orientation: bool) -> dict:
    """What :meth:`~armcal.calibrator.Calibrator.pose_uncertainty` needs outside the joint region
    of the fit poses ``q_seen``: the region (:class:`JointRegion`) and the 95 % quantiles of the
    *skeleton's* residual norms on the uncertainty model's poses ``part`` (mm, deg). There the
    model's correction over its skeleton was never validated, so its error is bounded only by the
    skeleton's plus the correction itself."""
    Pt, Rt = predictor.skeleton_base(part.q, part.target)
    dP, dpsi = predictor.base_residuals(part, Pt, Rt)
    rot = None if dpsi is None or not orientation else float(np.degrees(np.quantile(np.linalg.norm(dpsi, axis=-1), 0.95)))
    return {"region": JointRegion.of(learning_joints(predictor.geometric.robot, q_seen)).to_dict(), "outside_pos_mm": float(np.quantile(np.linalg.norm(dP, axis=-1), 0.95)), "outside_rot_deg": rot}


def outside_radii(info: dict | None, predictor: Predictor, q: np.ndarray, target, radii: tuple[np.ndarray, np.ndarray | None]) -> tuple[np.ndarray, np.ndarray | None]:
    """The radii ``(r_pos, r_rot)`` raised outside the fit poses' joint region (``info``: the
    model's ``uncertainty_info_``): ``max(r, (1 − w)·r_out)``, ``w`` the region's fade weight (1
    inside, 0 at FADE_DEG outside, as the networks fade) and ``r_out = skeleton's 95 % residual +
    ‖model − skeleton‖`` at the pose (the triangle inequality on an unvalidated correction).
    Inside the region the GP's radius stands."""
    r_pos, r_rot = radii
    info = info or {}
    if not info.get("region"):
        return r_pos, r_rot
    w = JointRegion.from_dict(info["region"]).weight(torch.as_tensor(learning_joints(predictor.geometric.robot, q))).numpy()
    out = np.flatnonzero(w < 1.0)
    if not out.size:
        return r_pos, r_rot
    tg = target if target is None or np.ndim(target) == 0 else np.asarray(target, dtype=object)[out]
    Pm, Rm = predictor.pose(q[out], tg)
    Pt, Rt = predictor.skeleton_base(q[out], tg)
    r_pos = r_pos.copy()
    r_pos[out] = np.maximum(r_pos[out], (1.0 - w[out]) * (info["outside_pos_mm"] + np.linalg.norm(Pm - Pt, axis=-1)))
    if r_rot is not None and info.get("outside_rot_deg") is not None:
        r_rot = r_rot.copy()
        r_rot[out] = np.maximum(r_rot[out], (1.0 - w[out]) * (info["outside_rot_deg"] + orientation_errors(Rm, Rt)))
    return r_pos, r_rot


def fit_uncertainty(spec: FitSpec, model: ModelFit, predictor: Predictor, data: Measurements) -> UncertaintyFit:
    """The uncertainty model of a non-gp method: a :class:`ResidualGP` on the final model's
    (``predictor``'s) base-frame residuals on poses it did not train on (``model.honest_rows``:
    the validation split where networks were kept), else on every row that is not an outlier; at
    most UNCERTAINTY_MAX_POSES of them (seeded). Only its variance is used."""
    if model.honest_rows is not None:
        rows, where = np.asarray(model.honest_rows, dtype=int), "validation split (not trained on)"
    else:
        rows, where = inlier_rows(data.n, model.rejected_rows), "every training pose (a model of few parameters)"
    if len(rows) < UNCERTAINTY_MIN_POSES:
        return UncertaintyFit(None, {"model": None, "reason": f"only {len(rows)} poses the model did not train on (needs {UNCERTAINTY_MIN_POSES})"})
    if len(rows) > UNCERTAINTY_MAX_POSES:
        rows = np.sort(np.random.default_rng(spec.seed).choice(rows, size=UNCERTAINTY_MAX_POSES, replace=False))
    part = data.subset(rows)
    P, R = predictor.pose(part.q, part.target)
    dP, dpsi = predictor.base_residuals(part, P, R)
    gp = new_gp(spec, UNCERTAINTY_GP).fit(learning_joints(predictor.geometric.robot, part.q), dP, dpsi if spec.orientation else None, point_sigma_mm=point_sigma_mm(part))
    info = {"model": "residual_gp", "fitted_on": where, "n_poses": int(len(rows)), "mean_applied": False} | outside_entry(predictor, data.q, part, spec.orientation)
    return UncertaintyFit(gp, info)
