"""The joint-error model of the LM skeleton chosen on honest errors: :class:`JointErrorSelector`.

Candidates are tried in order — ``none``, ``all`` (harmonics + gravity), and ``gravity`` alone
only when ``all`` is too ill-conditioned or failed — each identified by the LM and scored on
poses it was not identified on: the validation split (:meth:`JointErrorSelector.on_validation`)
or, for a campaign too small for one or a method without one, K-fold cross-validation on every
pose (:meth:`JointErrorSelector.by_kfold`). A joint-error model is taken only if it is well
conditioned and lowers the honest RMSE enough, significantly (:func:`choose`). Each selection
returns a :class:`Selection`: the chosen identification and the record stored as
``joint_error_choice_``.

The selector owns the K-fold skeletons' residuals (:meth:`JointErrorSelector.kfold_residuals`),
kept per kind and campaign for one fit, so the residual stack reuses those the choice computed.

Tests patch ``armcal.fitting.joint_errors.identify``: every identification of this stage (the
candidates and the K-fold skeletons) goes through that name.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from armcal.data.measurements import Measurements, pose_folds
from armcal.errors import ArmcalError
from armcal.fitting.rules import MIN_VALIDATION_POSES, significant
from armcal.fitting.spec import FitSpec
from armcal.geometry.metrics import position_errors
from armcal.geometry.rotations import rotation_error
from armcal.identification.identify import IdentificationResult, identify

__all__ = ["AUTO_MAX_CONDITION", "AUTO_MIN_GAIN", "KFOLD_FOLDS", "JointErrorSelector", "Selection", "choose"]

AUTO_MAX_CONDITION = 1e3  # a joint-error model must be at least this well conditioned to be chosen
AUTO_MIN_GAIN = 0.05  # … and improve the validation RMSE by this share
KFOLD_FOLDS = 5  # folds of the K-fold joint-error choice on small campaigns and of the skeleton's honest residuals


@dataclass(frozen=True)
class Selection:
    """A joint-error selection: ``result``, the chosen kind's identification, and ``record``,
    what the choice saw (``joint_error_choice_``: per kind its honest RMSE and condition number,
    failed kinds, ``"chosen"``, and for a K-fold choice its folds and reason)."""

    result: IdentificationResult
    record: dict


def candidates(fits: dict):
    """The joint-error kinds tried, in order: none, all (harmonics + gravity), and gravity alone
    only when ``all`` (once tried) is too ill-conditioned to be chosen, or failed."""
    yield "none"
    yield "all"
    if "all" not in fits or fits["all"][0].condition_number > AUTO_MAX_CONDITION:
        yield "gravity"


def choose(fits: dict, label: str, extra: dict | None = None) -> tuple[str, dict]:
    """The kind among ``fits`` (kind → (identification, honest per-pose position errors mm)) to
    take, and the record of the choice (``label``: the name of its RMSE entry; ``extra``: entries
    added to it). A joint-error model is taken only if it is well conditioned (condition number
    below AUTO_MAX_CONDITION: harmonics fitted on a small arc of a joint extrapolate badly) and
    lowers the honest position RMSE by at least AUTO_MIN_GAIN, significantly (the test that keeps
    a network branch: :func:`~armcal.fitting.rules.significant`); else none. Errors of None: a
    kind not scored (too ill-conditioned to be worth it, or not identifiable on a fold)."""
    rmse = {k: None if e is None else float(np.sqrt(np.mean(e**2))) for k, (_, e) in fits.items()}
    best = "none"
    for kind in ("all", "gravity"):
        if kind in fits and rmse[kind] is not None and fits[kind][0].condition_number <= AUTO_MAX_CONDITION and rmse[kind] < (1.0 - AUTO_MIN_GAIN) * rmse[best] and significant(fits[best][1], fits[kind][1]):
            best = kind
    return best, {k: {label: rmse[k], "condition_number": fits[k][0].condition_number} for k in fits} | (extra or {}) | {"chosen": best}


class JointErrorSelector:
    """Chooses the LM skeleton's joint-error model for one fit (``spec``) and keeps the K-fold
    skeletons' residuals it computed (per kind and campaign) for the rest of that fit."""

    def __init__(self, spec: FitSpec):
        self.spec = spec
        self._kfold_cache: dict = {}

    def _candidate_fit(self, data: Measurements, kind: str, failed: dict) -> IdentificationResult | None:
        """The LM skeleton with joint-error model ``kind``, or None where a kind beyond ``none``
        does not converge or fit (its reason goes into ``failed``): a candidate of the automatic
        choice that fails is not chosen, it does not end the calibration."""
        try:
            return identify(data, self.spec.robot, "lm", {**self.spec.options, "joint_errors": kind})
        except ArmcalError as exc:
            if kind == "none":
                raise
            failed[kind] = {"failed": str(exc)}
            return None

    def on_validation(self, train: Measurements, val: Measurements) -> Selection:
        """The LM skeleton on ``train`` with the joint-error model that the validation split
        ``val`` supports (the rules of :func:`choose`, on the validation poses' errors)."""
        fits, failed = {}, {}
        for kind in candidates(fits):
            res = self._candidate_fit(train, kind, failed)
            if res is not None:
                fits[kind] = (res, position_errors(val.position, res.model.pose(val.q, val.session, val.target)[0]))
        best, record = choose(fits, "validation_rmse_mm", failed)
        return Selection(fits[best][0], record)

    def by_kfold(self, data: Measurements, n_val: int | None) -> Selection:
        """The joint-error model chosen by K-fold cross-validation on every pose, for a campaign
        too small for a validation split (``n_val`` poses) or a method without one (``n_val``
        None: ``lm`` and ``gp`` with ``joint_errors="auto"``): every pose's error from the
        skeleton identified on the other folds, each kind on the same folds (paired), then the
        rules of :func:`choose`. Its result is the chosen kind's identification on every pose
        (none, when the campaign is too small to cross-validate)."""
        opts = self.spec.options
        why = f"only {n_val} validation poses (needs {MIN_VALIDATION_POSES})" if n_val is not None else f"method {self.spec.method}"
        if data.n < MIN_VALIDATION_POSES:
            record = {"chosen": "none", "reason": f"{why}; only {data.n} poses for a K-fold choice (needs {MIN_VALIDATION_POSES})"}
            return Selection(identify(data, self.spec.robot, "lm", {**opts, "joint_errors": "none"}), record)
        fits, failed = {}, {}
        for kind in candidates(fits):
            res = self._candidate_fit(data, kind, failed)
            if res is None:
                continue
            held = self.kfold_residuals(data, kind) if kind == "none" or res.condition_number <= AUTO_MAX_CONDITION else None
            fits[kind] = (res, None if held is None else held["honest"])
        if fits["none"][1] is None:
            return Selection(fits["none"][0], {"chosen": "none", "reason": f"{why}; a fold of {data.n} poses is too small to identify the skeleton"})
        best, record = choose(fits, "cv_rmse_mm", failed | {"folds": KFOLD_FOLDS, "reason": f"{why}: chosen by {KFOLD_FOLDS}-fold cross-validation on all {data.n} poses"})
        return Selection(fits[best][0], record)

    def kfold_residuals(self, part: Measurements, kind: str) -> dict | None:
        """The LM skeleton with joint errors ``kind`` (same options) identified KFOLD_FOLDS times
        on ``part``, each time without one fold (folds seeded by the fit's seed, so every kind and
        the stack see the same ones): ``{"fold": (N,), "dP": (K, N, 3) mm, "dpsi": (K, N, 3) rad or
        None}``, skeleton k's base-frame residuals at every row, and ``"honest"``: (N,) norms of
        each row's own fold's position residual (the skeleton not identified on it). None when a
        fold is too small to identify the skeleton. Kept per kind and campaign, so that the
        joint-error choice and the stack share them."""
        spec = self.spec
        hit = self._kfold_cache.get(kind)
        if hit is not None and hit[0].shape == part.q.shape and np.array_equal(hit[0], part.q) and np.array_equal(hit[1], part.position):
            return hit[2]
        fold = pose_folds(part.q, KFOLD_FOLDS, spec.seed)  # a pose measured more than once: all its rows in one fold
        dP = np.zeros((KFOLD_FOLDS, part.n, 3))
        dpsi = np.zeros((KFOLD_FOLDS, part.n, 3)) if spec.orientation and part.has_orientation else None
        out = {"fold": fold, "dP": dP, "dpsi": dpsi}
        try:
            for f in range(KFOLD_FOLDS):
                model = identify(part.subset(np.flatnonzero(fold != f)), spec.robot, "lm", {**spec.options, "joint_errors": kind}).model
                P_mb, R_mb = model.to_base(part.position, part.rotation, part.session)
                T = model.base_target(part.q, part.target).numpy()
                dP[f] = P_mb - T[:, :3, 3]
                if dpsi is not None:
                    dpsi[f] = rotation_error(torch.as_tensor(R_mb), torch.as_tensor(T[:, :3, :3])).numpy()
        except ArmcalError:  # a fold too small to identify the skeleton, or without a session
            out = None
        if out is not None:
            out["honest"] = np.linalg.norm(dP[fold, np.arange(part.n)], axis=-1)
        self._kfold_cache[kind] = (part.q.copy(), part.position.copy(), out)
        return out
