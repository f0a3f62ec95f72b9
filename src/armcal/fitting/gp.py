"""The ``gp`` method's stage: the LM skeleton on every pose plus a Gaussian-process residual model
(:class:`~armcal.learning.gp.ResidualGP`) on its base-frame residuals, ``P = P_t + ΔP``,
``R = Exp(δψ)·R_t``; the GP's calibrated 95 % radius is the model's uncertainty.

Identifications go through :mod:`armcal.fitting.skeleton` (patch ``identify`` there).
"""

from __future__ import annotations

import numpy as np

from armcal.data.measurements import Measurements
from armcal.data.uncertainty import point_sigma_mm
from armcal.fitting.forward import Predictor
from armcal.fitting.joint_errors import JointErrorSelector
from armcal.fitting.rules import robust_outliers
from armcal.fitting.skeleton import fit_skeleton
from armcal.fitting.spec import FitSpec
from armcal.fitting.state import ModelFit, UncertaintyFit
from armcal.fitting.uncertainty import new_gp, outside_entry
from armcal.learning.encoding import learning_joints
from armcal.learning.gp import GP_METHOD

__all__ = ["fit_gp_method"]


def fit_gp_method(spec: FitSpec, selector: JointErrorSelector, data: Measurements) -> tuple[ModelFit, UncertaintyFit]:
    """The gp method: the LM skeleton on every pose, then the GP on its base-frame residuals
    of the rows that are not outliers (LM-flagged, or beyond NETWORK_OUTLIER_SIGMA robust
    sigmas of the skeleton's position residual). Returns the model and its uncertainty (the
    same GP)."""
    skeleton = fit_skeleton(spec, selector, data)
    predictor = Predictor.of(spec.method, skeleton.geometric, num_threads=spec.num_threads)
    Pt, Rt = predictor.skeleton_base(data.q, data.target)
    dP, dpsi = predictor.base_residuals(data, Pt, Rt)
    keep = ~robust_outliers(np.linalg.norm(dP, axis=-1))
    if spec.keeps_every_row:
        keep[:] = True
    else:
        keep[list(skeleton.identification.outliers)] = False
    rejected = [int(i) for i in np.flatnonzero(~keep)]
    kept = {"position": "gp", "orientation": "gp" if data.has_orientation else None}
    sigma = point_sigma_mm(data)
    gp = new_gp(spec, GP_METHOD).fit(learning_joints(skeleton.geometric.robot, data.q)[keep], dP[keep], None if dpsi is None else dpsi[keep], point_sigma_mm=None if sigma is None else sigma[keep])
    info = {"model": "residual_gp", "fitted_on": "the gp method's own GP (its training poses, K-fold calibrated)", "n_poses": int(keep.sum()), "mean_applied": True}
    info |= outside_entry(predictor, data.q, data.subset(keep), spec.orientation)
    return ModelFit(skeleton, rejected, kept, gp=gp), UncertaintyFit(gp, info)
