"""The network stage of ``hybrid``, ``coupled`` and ``dnn``: the skeleton on the training split,
the residual networks on its inlier residuals, and the keep-the-better test of each branch on the
validation split (:func:`fit_networks`); with too few validation poses for any branch to be kept,
the LM skeleton alone on every pose (:func:`fit_without_networks`).

The networks correct the pose in the robot base frame (``P = P_t + ΔP``, ``R = ΔR·R_t``). A branch
is kept only if it beats the skeleton alone on the validation poses: a one-sided Wilcoxon
signed-rank test on the paired per-pose errors at p < KEEP_P_VALUE, on at least
MIN_VALIDATION_POSES poses, and a lower RMSE (:func:`branch_tests`). Rows the LM flags as
outliers, and rows beyond NETWORK_OUTLIER_SIGMA robust sigmas of the skeleton residual, are left
out of the networks (:func:`inliers`).

Identifications go through :mod:`armcal.fitting.skeleton` and :mod:`armcal.fitting.joint_errors`
(patch ``identify`` there); training through :func:`armcal.learning.training.train_residual_networks`.
"""

from __future__ import annotations

import numpy as np

from armcal.data.measurements import Measurements
from armcal.fitting.forward import Predictor, skeleton_base
from armcal.fitting.joint_errors import JointErrorSelector
from armcal.fitting.rules import KEEP_P_VALUE, MIN_VALIDATION_POSES, robust_outliers, wilcoxon_greater
from armcal.fitting.skeleton import Skeleton, fit_skeleton, refit_on_every_pose
from armcal.fitting.spec import FitSpec
from armcal.fitting.state import ModelFit
from armcal.geometry.metrics import error_report, orientation_errors, position_errors
from armcal.learning.encoding import learning_joints
from armcal.learning.forward import JointRegion
from armcal.learning.training import ResidualSet, train_residual_networks

__all__ = ["branch_tests", "fit_networks", "fit_without_networks", "inliers"]


def inliers(s: ResidualSet, flagged: set) -> np.ndarray:
    """Rows of a ResidualSet kept for the networks: not flagged by the LM (indices into this
    set) and within NETWORK_OUTLIER_SIGMA robust sigmas of the skeleton position residual."""
    keep = ~robust_outliers(np.linalg.norm(s.P_meas - s.P_skel, axis=-1))
    if flagged:
        keep[[i for i in flagged if i < len(keep)]] = False
    return keep


def _subset(s: ResidualSet, keep: np.ndarray) -> ResidualSet:
    pick = lambda a: None if a is None else a[keep]  # noqa: E731
    return type(s)(s.q[keep], s.P_skel[keep], pick(s.R_skel), s.P_meas[keep], pick(s.R_meas))


def branch_tests(va: ResidualSet, Ph: np.ndarray, Rh: np.ndarray) -> dict:
    """Per branch, whether the networks beat the skeleton on the validation poses: a one-sided
    Wilcoxon signed-rank test on the paired per-pose errors (skeleton > networks) at
    KEEP_P_VALUE, on at least MIN_VALIDATION_POSES poses, and a lower RMSE."""
    pairs = {"position": (position_errors(va.P_meas, va.P_skel), position_errors(va.P_meas, Ph))}
    if va.R_meas is not None:
        pairs["orientation"] = (orientation_errors(va.R_meas, va.R_skel), orientation_errors(va.R_meas, Rh))
    out = {}
    for branch, (e_skel, e_net) in pairs.items():
        n = len(e_skel)
        p = wilcoxon_greater(e_skel, e_net)
        better = float(np.sqrt(np.mean(e_net**2))) < float(np.sqrt(np.mean(e_skel**2))) if n else False
        kept = bool(better and n >= MIN_VALIDATION_POSES and p < KEEP_P_VALUE)
        why = "significant" if kept else (f"only {n} validation poses (needs {MIN_VALIDATION_POSES})" if n < MIN_VALIDATION_POSES else ("not better" if not better else f"p = {p:.3g} ≥ {KEEP_P_VALUE}"))
        out[branch] = {"test": "wilcoxon signed-rank, one-sided (skeleton > networks)", "p_value": p, "n": int(n), "kept": kept, "reason": why}
    return out


def fit_without_networks(spec: FitSpec, selector: JointErrorSelector, data: Measurements) -> ModelFit:
    """Too few validation poses for any network branch to be kept: no networks, the LM
    skeleton on every pose, with the joint errors asked for, or else those that K-fold
    cross-validation on every pose supports (:meth:`JointErrorSelector.by_kfold`)."""
    n_val = spec.n_val
    if spec.joint_errors in (None, "auto"):
        sel = selector.by_kfold(data, n_val)
        res, choice = sel.result, sel.record
    else:
        res, choice = None, None
    skeleton = refit_on_every_pose(spec, data, None) if res is None else Skeleton.of(res, choice)
    kept = {"position": "skeleton", "orientation": "skeleton" if data.has_orientation else None}
    why = f"only {n_val} validation poses (needs {MIN_VALIDATION_POSES}): networks not trained"
    validation = {"n": int(n_val), "tests": {b: {"test": None, "p_value": None, "n": int(n_val), "kept": False, "reason": why} for b, v in kept.items() if v}}
    return ModelFit(skeleton, list(skeleton.identification.outliers), kept, validation=validation)


def fit_networks(spec: FitSpec, selector: JointErrorSelector, data: Measurements) -> ModelFit:
    """Skeleton on the training split, then the residual networks on the rows that are not
    outliers, then the keep-the-better test of each branch on the validation split; where no
    branch is kept (LM prior), the LM skeleton identified on every pose."""
    rows_train, rows_val = spec.rows_train, spec.rows_val
    train, val = data.subset(rows_train), data.subset(rows_val)
    skeleton = fit_skeleton(spec, selector, train, val)
    geo, ident = skeleton.geometric, skeleton.identification
    sets = []
    for part in (train, val):
        P, R = geo.to_base(part.position, part.rotation, part.session) if spec.method != "dnn" else (part.position, part.rotation)
        Pt, Rt = skeleton_base(geo, spec.method, part.q, part.target)
        sets.append(ResidualSet(learning_joints(geo.robot, part.q), Pt, Rt if part.has_orientation else None, P, R))  # the learners' joints (stroke angles)
    lm_out = set(ident.outliers) if ident is not None else set()
    if spec.keeps_every_row:  # the user keeps every row: so do the networks
        keep_a, keep_v = np.ones(train.n, dtype=bool), np.ones(val.n, dtype=bool)
    else:
        keep_a, keep_v = inliers(sets[0], lm_out), inliers(sets[1], set())
    rejected = sorted(int(rows_train[i]) for i in np.flatnonzero(~keep_a)) + sorted(int(rows_val[i]) for i in np.flatnonzero(~keep_v))
    tr, va = _subset(sets[0], keep_a), _subset(sets[1], keep_v)
    honest = rows_val[keep_v]
    mode = "coupled" if spec.method == "coupled" else "decoupled"
    networks, history = train_residual_networks(tr, va, config=spec.train_config, mode=mode, progress=spec.progress)
    kept = {"position": "network", "orientation": "network" if data.has_orientation else None}
    region = JointRegion.of(tr.q) if spec.method != "dnn" else None
    predictor = Predictor.of(spec.method, geo, networks=networks, kept=kept, region=region, num_threads=spec.num_threads)
    Ph, Rh = predictor.pose(val.q[keep_v], val.target[keep_v] if val.target is not None else None)
    validation = {"n": len(va.q), "skeleton": error_report(va.P_meas, va.R_meas, va.P_skel, va.R_skel)}
    validation["networks"] = error_report(va.P_meas, va.R_meas, Ph, Rh if va.R_meas is not None else None)
    validation["tests"] = tests = branch_tests(va, Ph, Rh)
    if spec.keep_better and spec.method != "dnn":
        for branch, t in tests.items():
            if not t["kept"]:
                kept[branch] = "skeleton"
        if all(v in ("skeleton", None) for v in kept.values()) and spec.prior == "lm":
            skeleton = refit_on_every_pose(spec, data, skeleton.joint_error_choice)  # its few parameters leave the residuals nearly honest
            rejected, honest = list(skeleton.identification.outliers), None
    return ModelFit(skeleton, rejected, kept, networks=networks, history=history, region=region, validation=validation, honest_rows=honest)
