"""The fitted state of a calibrator, and the stage results it is assembled from.

:class:`FittedState` lists every fitted attribute once: :meth:`Calibrator.fit
<armcal.calibrator.Calibrator.fit>` assembles it from the stages' results (:class:`ModelFit`,
:class:`UncertaintyFit`), :func:`armcal.fitting.store.read_state` reads it from a model
directory, and both copy it onto the calibrator with :meth:`FittedState.apply`;
:meth:`FittedState.of` reads it back for :func:`armcal.fitting.store.write_state`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from armcal.fitting.skeleton import Skeleton
from armcal.identification.identify import IdentificationResult
from armcal.learning.forward import JointRegion
from armcal.learning.gp import ResidualGP
from armcal.learning.networks import ResidualNetworks
from armcal.learning.stack import ResidualStack
from armcal.learning.training import TrainConfig
from armcal.model.geometric import GeometricModel
from armcal.model.robot import Robot

__all__ = ["FittedState", "ModelFit", "UncertaintyFit"]


@dataclass(frozen=True)
class ModelFit:
    """What a model stage gives (the skeleton, network and gp stages): the model that predicts.

    Attributes:
        skeleton: the :class:`~armcal.fitting.skeleton.Skeleton` (geometric model, its
            identification and the joint-error choice).
        rejected_rows: row indices of the fit data left out as outliers.
        kept: which correction each branch uses (``{"position": "network" | "skeleton" | "gp",
            "orientation": … or None}``; empty for the geometric methods).
        networks, history, region, validation: the residual networks, their training history,
            the joint region they were trained on and the validation report (None without).
        honest_rows: rows of the fit data the final model did not train on (the validation
            split's inliers where networks were kept), or None: every inlier row is nearly
            honest (a skeleton of few parameters identified on every pose).
        gp: the ``gp`` method's :class:`ResidualGP`, else None.
    """

    skeleton: Skeleton
    rejected_rows: list
    kept: dict = field(default_factory=dict)
    networks: ResidualNetworks | None = None
    history: dict | None = None
    region: JointRegion | None = None
    validation: dict | None = None
    honest_rows: np.ndarray | None = None
    gp: ResidualGP | None = None

    def parts(self) -> dict:
        """The forward model's parts (:func:`~armcal.fitting.forward.build_forward`'s keywords)."""
        return {"networks": self.networks, "kept": self.kept, "region": self.region, "gp": self.gp}


@dataclass(frozen=True)
class UncertaintyFit:
    """What the stack and uncertainty stages give: ``uncertainty`` (the model behind
    ``pose_uncertainty``: a :class:`ResidualGP`, a :class:`ResidualStack` or None), ``info`` (what
    it was fitted on, or why there is none) and ``stack`` (the residual stack, whose mean is
    applied, else None)."""

    uncertainty: ResidualGP | ResidualStack | None
    info: dict | None
    stack: ResidualStack | None = None


@dataclass(frozen=True)
class FittedState:
    """Every fitted attribute of a :class:`~armcal.calibrator.Calibrator`, under its name there.

    ``honest_rows_`` (rows of the fit data the final model did not train on, None where every
    inlier row is honest) exists after a fit only: a model directory does not store it, so it is
    None after a load. ``train_config_`` is None after a load too (``model.json`` keeps its dict).
    """

    robot_: Robot
    nominal_robot_: Robot | None
    geometric_: GeometricModel
    identification_: IdentificationResult | None
    orientation_: bool
    joint_error_choice_: dict | None = None
    networks_: ResidualNetworks | None = None
    kept_: dict = field(default_factory=dict)
    history_: dict | None = None
    region_: JointRegion | None = None
    validation_: dict | None = None
    train_config_: TrainConfig | None = None
    rejected_rows_: list = field(default_factory=list)
    provenance_: dict | None = None
    gp_: ResidualGP | None = None
    stack_: ResidualStack | None = None
    uncertainty_: ResidualGP | ResidualStack | None = None
    uncertainty_info_: dict | None = None
    fit_seconds_: float | None = None
    honest_rows_: np.ndarray | None = None

    @classmethod
    def assemble(cls, *, robot: Robot, orientation: bool, model: ModelFit, uncertainty: UncertaintyFit, **entries) -> "FittedState":
        """The state of a fit from its stages' results; ``entries``: the other attributes
        (``train_config_``, ``provenance_``, ``fit_seconds_``)."""
        sk = model.skeleton
        return cls(
            robot_=robot, nominal_robot_=robot, geometric_=sk.geometric, identification_=sk.identification, orientation_=orientation,
            joint_error_choice_=sk.joint_error_choice, networks_=model.networks, kept_=model.kept, history_=model.history, region_=model.region,
            validation_=model.validation, rejected_rows_=model.rejected_rows, gp_=model.gp, stack_=uncertainty.stack, uncertainty_=uncertainty.uncertainty,
            uncertainty_info_=uncertainty.info, honest_rows_=model.honest_rows, **entries,
        )

    @classmethod
    def of(cls, cal) -> "FittedState":
        """The fitted state held by ``cal`` (None for an attribute it lacks)."""
        return cls(**{f.name: getattr(cal, f.name, None) for f in fields(cls)})

    def apply(self, cal) -> None:
        """Set every fitted attribute of ``cal`` from this state."""
        for f in fields(self):
            setattr(cal, f.name, getattr(self, f.name))
