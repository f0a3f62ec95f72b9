"""The residual-stack stage (:func:`fit_stack`): :class:`~armcal.learning.stack.ResidualStack` on
top of a ``hybrid`` / ``coupled`` model with the LM prior, which then also gives the model's
uncertainty (its mean is applied).

The networks member learns the final model's residuals (when a branch was kept), the skeleton
member the skeleton's; weights and radius scale come from the validation rows, or, without
networks, from K-fold skeleton residuals where the skeleton's in-sample residuals would flatter
it (:func:`skeleton_folds`; the K-fold skeletons come from the fit's
:class:`~armcal.fitting.joint_errors.JointErrorSelector`, patch ``identify`` there).
"""

from __future__ import annotations

import numpy as np

from armcal._threads import limit_threads
from armcal.data.measurements import Measurements
from armcal.data.uncertainty import point_sigma_mm
from armcal.fitting.forward import Predictor
from armcal.fitting.joint_errors import JointErrorSelector
from armcal.fitting.spec import FitSpec
from armcal.fitting.state import ModelFit, UncertaintyFit
from armcal.fitting.uncertainty import UNCERTAINTY_MIN_POSES, inlier_rows, outside_entry
from armcal.learning.encoding import learning_joints
from armcal.learning.stack import ResidualStack

__all__ = ["STACK_MIN_DOF_RATIO", "fit_stack", "skeleton_folds"]

STACK_MIN_DOF_RATIO = 100  # a skeleton-only stack compares against K-fold skeleton residuals below this many residual values per parameter


def skeleton_folds(spec: FitSpec, selector: JointErrorSelector, model: ModelFit, part: Measurements) -> dict | None:
    """The K-fold skeletons' base-frame residuals on ``part``
    (:meth:`JointErrorSelector.kfold_residuals`, with the skeleton's joint-error model) when its
    in-sample residuals would flatter it, i.e. when it has more than one parameter per
    STACK_MIN_DOF_RATIO residual values; else None (its own residuals are fair)."""
    ident = model.skeleton.identification
    if ident is None or part.n * (6 if spec.orientation else 3) >= STACK_MIN_DOF_RATIO * max(int(ident.n_identified), 1):
        return None
    return selector.kfold_residuals(part, spec.lm_joint_errors(model.skeleton.joint_error_choice))


def fit_stack(spec: FitSpec, selector: JointErrorSelector, model: ModelFit, predictor: Predictor, data: Measurements) -> UncertaintyFit:
    """The residual stack (:class:`ResidualStack`) on the rows that are not outliers: the
    networks member on the final model's (``predictor``'s) residuals (when a branch was kept),
    the skeleton member on the skeleton's; weights and radius scale on the validation rows. It
    replaces the uncertainty model (its mean is applied)."""
    rows = inlier_rows(data.n, model.rejected_rows)
    part = data.subset(rows)
    Pt, Rt = predictor.skeleton_base(part.q, part.target)
    skel = predictor.base_residuals(part, Pt, Rt)
    networks = model.networks is not None and any(v == "network" for v in (model.kept or {}).values()) and model.honest_rows is not None
    res, honest = None, None
    if networks:
        P, R = predictor.pose(part.q, part.target)
        res = predictor.base_residuals(part, P, R)
        honest = np.flatnonzero(np.isin(rows, np.asarray(model.honest_rows, dtype=int)))
    if not spec.orientation:
        skel, res = (skel[0], None), None if res is None else (res[0], None)
    if len(rows) < UNCERTAINTY_MIN_POSES or (networks and len(honest) < UNCERTAINTY_MIN_POSES):
        return UncertaintyFit(None, {"model": None, "reason": f"only {len(rows)} poses ({0 if honest is None else len(honest)} honest) for the residual stack (needs {UNCERTAINTY_MIN_POSES})"})
    skel_honest = None if networks else skeleton_folds(spec, selector, model, part)
    with limit_threads(spec.num_threads, blas=True):
        folds = None if skel_honest is None else (skel_honest["fold"], skel_honest["dP"], skel_honest["dpsi"])
        stack = ResidualStack(seed=spec.seed, gp=spec.gp).fit(learning_joints(predictor.geometric.robot, part.q), res, skel, honest, skeleton_folds=folds, point_sigma_mm=point_sigma_mm(part))
    where = "validation split (not trained on by the networks), K-fold" if networks else "every pose, K-fold"
    info = {"model": "residual_stack", "fitted_on": where, "n_poses": int(len(rows)), "n_scale": stack.n_scale_, "weight": stack.weight_, "applied": stack.applied_, "mean_applied": any(stack.applied_.values())}
    info |= outside_entry(predictor, data.q, part, spec.orientation)
    return UncertaintyFit(stack, info, stack=stack)
