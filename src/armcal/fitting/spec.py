"""What one fit is asked to do, fixed before it starts: :class:`FitSpec`, built once per fit.

The spec holds the loaded robot, the method and its prior, the identification options (and the
joint-error request apart from them), the training settings, the GP settings, what to fit after
the model (residual stack, uncertainty model) and the one seeded train / validation split.
Every stage of :meth:`armcal.calibrator.Calibrator.fit` reads it; none changes it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from types import MappingProxyType
from typing import Callable, Mapping

import numpy as np

from armcal.data.measurements import Measurements, split_rows
from armcal.errors import ArmcalError, DataError
from armcal.identification.identify import IdentificationOptions
from armcal.learning.training import TrainConfig, resolve_config
from armcal.methods import METHODS, NETWORK_METHODS, PRIORS
from armcal.model.robot import Robot, load_robot

__all__ = ["FitSpec", "SETTINGS", "identification_options"]

SETTINGS = ("robot", "method", "prior", "preset", "params", "identification", "val_fraction", "seed", "keep_better", "progress", "num_threads", "uncertainty", "gp", "residual_gp")
"""The :class:`~armcal.calibrator.Calibrator` parameters a fit reads (its ``__init__`` keywords)."""


def identification_options(identification) -> tuple[dict, str | None]:
    """The identification options (a dict, an :class:`IdentificationOptions` or None) without
    ``joint_errors``, and the ``joint_errors`` request (None when not given). ``"auto"`` is a
    calibrator-level choice, resolved by the joint-error selection before anything reaches
    :class:`IdentificationOptions` (which knows only the concrete kinds)."""
    opts = identification
    if isinstance(opts, IdentificationOptions):
        opts = asdict(opts)
    opts = dict(opts or {})
    return opts, opts.pop("joint_errors", None)


def check_settings(method: str, prior: str, val_fraction) -> None:
    """Every parameter rule of the calibrator in one place: ArmcalError naming the valid values."""
    if method not in METHODS:
        raise ArmcalError(f"unknown method {method!r}: expected one of {', '.join(METHODS)}")
    if prior not in PRIORS:
        raise ArmcalError(f"unknown prior {prior!r}: expected one of {', '.join(PRIORS)}")
    if not (0.0 < float(val_fraction) < 0.5):
        raise ArmcalError(f"val_fraction must be in (0, 0.5), found {val_fraction}")


def check_joints(data: Measurements, robot) -> None:
    """One line where the data's joints do not fit the robot: another joint count."""
    q = np.asarray(data.q)
    if q.ndim != 2 or q.shape[1] != robot.n_joints:
        raise DataError(f"the data have {q.shape[-1] if q.ndim else 0} joint columns but robot {robot.name} has {robot.n_joints} joints; "
                        "calibrate with the robot the data were measured on (one column q1…qN per joint)")


@dataclass(frozen=True, eq=False)
class FitSpec:
    """One fit's fixed inputs (frozen; build it with :meth:`build`).

    Attributes:
        robot: the loaded nominal robot the fit starts from.
        method, prior, seed, keep_better: the calibrator's settings.
        options: identification options without ``joint_errors`` (read-only; copy it to pass it on).
        joint_errors: the joint-error request (``None``, ``"auto"`` or a concrete kind).
        orientation: the fit data have orientations.
        train_config: the training settings (preset, the user's parameters, the fit's seed) of
            a network method, else None.
        gp: the user's :class:`~armcal.learning.gp.ResidualGP` settings (``gp=``), or None.
        residual_gp, uncertainty: fit the residual stack / an uncertainty model after the model.
        rows_train, rows_val: the one seeded validation split (sorted row indices; every
            pose's rows on one side).
        num_threads: torch threads for the fit's predictions; progress: the training callback.
    """

    robot: Robot
    method: str
    prior: str
    seed: int
    keep_better: bool
    options: Mapping
    joint_errors: str | None
    orientation: bool
    train_config: TrainConfig | None
    gp: dict | None
    residual_gp: bool
    uncertainty: bool
    rows_train: np.ndarray
    rows_val: np.ndarray
    num_threads: int | None
    progress: Callable | None

    @classmethod
    def build(cls, data: Measurements, *, robot, method, prior, preset, params, identification, val_fraction, seed, keep_better, progress, num_threads, uncertainty, gp, residual_gp) -> "FitSpec":
        """The spec of fitting ``data`` with these calibrator settings (:data:`SETTINGS`);
        ArmcalError for a setting out of range."""
        check_settings(method, prior, val_fraction)
        loaded = load_robot(robot)
        check_joints(data, loaded)
        opts, joint_errors = identification_options(identification)
        config = None
        if method in NETWORK_METHODS:
            cfg = resolve_config(preset, params)
            config = type(cfg).from_dict({"seed": int(seed)}, base=cfg)
        rows_train, rows_val = split_rows(data.q, (1.0 - val_fraction, val_fraction), seed)  # as Measurements.split draws it
        return cls(
            robot=loaded, method=method, prior=prior, seed=seed, keep_better=keep_better, options=MappingProxyType(opts), joint_errors=joint_errors,
            orientation=data.has_orientation, train_config=config, gp=gp, residual_gp=bool(residual_gp), uncertainty=bool(uncertainty),
            rows_train=rows_train, rows_val=rows_val, num_threads=num_threads, progress=progress,
        )

    @property
    def n_val(self) -> int:
        """Poses of the validation split."""
        return len(self.rows_val)

    @property
    def keeps_every_row(self) -> bool:
        """The user keeps every row (``outliers="keep"``): so do the networks and the GPs."""
        return self.options.get("outliers") == "keep"

    @property
    def wants_stack(self) -> bool:
        """The residual stack is asked for and applies (``hybrid`` / ``coupled`` on the LM prior)."""
        return self.residual_gp and self.method in ("hybrid", "coupled") and self.prior == "lm"

    def lm_joint_errors(self, choice: dict | None) -> str:
        """The joint-error kind of the LM skeleton: the one chosen (``choice``, the selection's
        record), else the one asked for, else ``none``."""
        return (choice or {}).get("chosen") or (self.joint_errors if self.joint_errors not in (None, "auto") else "none")
