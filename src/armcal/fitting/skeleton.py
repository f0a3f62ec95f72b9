"""The skeleton stage: the physical model of a fit (:func:`fit_skeleton`), its refit on every pose
(:func:`refit_on_every_pose`) and the pre-fit pose count (:func:`check_poses`).

The skeleton is the method's geometric model: the robot file as it stands (``nominal``, the
``nominal`` prior), registered base and tool frames (``frames``), the LM-identified kinematics
(``lm``, ``gp`` and the ``lm`` prior, with the joint-error model asked for or chosen by
:class:`~armcal.fitting.joint_errors.JointErrorSelector`), or none (``dnn``: identity frames).

Tests patch ``armcal.fitting.skeleton.identify``: every identification of this stage goes through
that name (the joint-error candidates go through :mod:`armcal.fitting.joint_errors`').
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from armcal.data.checks import check_enough_poses
from armcal.data.measurements import Measurements
from armcal.errors import ArmcalError
from armcal.fitting.joint_errors import JointErrorSelector
from armcal.fitting.rules import MIN_VALIDATION_POSES
from armcal.fitting.spec import FitSpec
from armcal.identification.identify import IdentificationResult, identify
from armcal.methods import GEOMETRIC_METHODS
from armcal.model.geometric import GeometricModel
from armcal.model.robot import Robot

__all__ = ["Skeleton", "check_poses", "fit_skeleton", "refit_on_every_pose"]

_GENERIC_POSES = 128  # a campaign this large has enough poses for any method (60 unknowns at most)


@dataclass(frozen=True)
class Skeleton:
    """A skeleton stage's result: ``geometric`` (the model), ``identification`` (its
    :class:`IdentificationResult`, None where nothing was identified) and ``joint_error_choice``
    (the record of the automatic joint-error choice, None where none was made)."""

    geometric: GeometricModel
    identification: IdentificationResult | None
    joint_error_choice: dict | None = None

    @classmethod
    def of(cls, res: IdentificationResult, choice: dict | None = None) -> "Skeleton":
        return cls(res.model, res, choice)


def fit_skeleton(spec: FitSpec, selector: JointErrorSelector, meas: Measurements, val: Measurements | None = None) -> Skeleton:
    """The method's skeleton identified on ``meas``; ``val``: the validation split of a network
    method, on which an automatic joint-error choice is made (when it has enough poses)."""
    robot = spec.robot
    if spec.method == "dnn":
        eye = np.eye(4)
        return Skeleton(GeometricModel(robot, {s: eye.copy() for s in meas.sessions[:1]}, {t: eye.copy() for t in meas.targets[:1]}), None)
    opts, joint_errors = dict(spec.options), spec.joint_errors
    if spec.method in GEOMETRIC_METHODS or spec.method == "gp":
        if joint_errors == "auto":
            if spec.method not in ("lm", "gp"):
                raise ArmcalError(f"joint_errors 'auto' chooses the joint errors of the LM skeleton: use it with --method lm, gp or hybrid (not {spec.method}), or give none, harmonics, gravity or all")
            sel = selector.by_kfold(meas, None)  # no validation split here: K-fold on every pose
            return Skeleton.of(sel.result, sel.record)
        kind = "lm" if spec.method == "gp" else spec.method
        return Skeleton.of(identify(meas, robot, kind, opts if joint_errors is None else {**opts, "joint_errors": joint_errors}))
    if spec.prior == "nominal":
        return Skeleton(GeometricModel.nominal(robot, meas.sessions, meas.targets), None)
    if spec.prior == "frames":
        return Skeleton.of(identify(meas, robot, "frames", opts))
    if joint_errors not in (None, "auto"):
        return Skeleton.of(identify(meas, robot, "lm", {**opts, "joint_errors": joint_errors}))
    if val is None or val.n < MIN_VALIDATION_POSES:  # networks trained anyway (keep_better=False): K-fold on the training split
        sel = selector.by_kfold(meas, 0 if val is None else val.n)
    else:
        sel = selector.on_validation(meas, val)
    return Skeleton.of(sel.result, sel.record)


def refit_on_every_pose(spec: FitSpec, data: Measurements, choice: dict | None) -> Skeleton:
    """The LM skeleton identified on every pose (training and validation), with the joint-error
    model chosen on the split (``choice``, kept in the result) or else the one asked for, as
    ``method="lm"`` would: the model of a fit whose networks were all dropped."""
    res = identify(data, spec.robot, "lm", {**spec.options, "joint_errors": spec.lm_joint_errors(choice)})
    return Skeleton.of(res, choice)


def _generic_unknowns(robot: Robot, kind: str, orientation: bool, joint_errors: str, labels: tuple) -> int:
    """Parameters ``identify(kind)`` takes on a well-spread campaign of this robot: noise-free
    nominal poses at _GENERIC_POSES seeded random joints within the limits, with the data's
    sessions and targets."""
    sessions, targets = labels
    lim = np.asarray(robot.limits(), dtype=np.float64)
    q = np.random.default_rng(0).uniform(lim[:, 0], lim[:, 1], size=(_GENERIC_POSES, robot.n_joints))
    session, target = np.resize(np.asarray(sessions), _GENERIC_POSES), np.resize(np.asarray(targets), _GENERIC_POSES)
    P, R = GeometricModel.nominal(robot, sessions, targets).pose(q, session, target)
    meas = Measurements(q=q, position=P, rotation=R if orientation else None, session=session, target=target)
    return identify(meas, robot, kind, {"joint_errors": joint_errors, "outliers": "keep", "accept_poor_fit": True}).n_identified


def check_poses(spec: FitSpec, data: Measurements) -> None:
    """One rule for every method (:func:`check_enough_poses`), on the unknowns the method's
    model has on a well-spread campaign: the count does not shrink with the data (the
    identifiable set of 4 poses is smaller than that of 40), so the advice is one number."""
    method = spec.method
    kind = {"hybrid": "lm", "coupled": "lm", "gp": "lm"}.get(method, method) if spec.prior == "lm" or method in GEOMETRIC_METHODS else spec.prior
    if kind in ("nominal", "dnn") or method == "dnn" or data.n >= _GENERIC_POSES:
        return
    je = spec.joint_errors if kind == "lm" and spec.joint_errors not in (None, "auto") else "none"
    check_enough_poses(data, _generic_unknowns(spec.robot, kind, data.has_orientation, je, (tuple(data.sessions), tuple(data.targets))), f"the '{method}' calibration")
