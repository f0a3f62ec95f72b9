"""The calibrator: one object for every method, scikit-learn style (``fit`` / ``predict`` / ``score``).

Methods:

* ``nominal`` — the robot file as it stands; ``frames`` — base and tool frames only (the honest
  "uncalibrated" figure on tracker data); ``lm`` — frames and kinematics by Levenberg–Marquardt.
* ``hybrid`` (default) — the paper's method: a physical skeleton (by default the LM-identified
  model; ``prior="frames"`` nominal kinematics with registered frames; ``prior="nominal"`` the robot
  file as it stands, as the paper does) plus two residual networks trained stage-wise (position
  with L1, then orientation with Frobenius, the other branch frozen).
* ``coupled`` — the same networks trained at once on the element-wise L1 pose loss (ablation).
* ``dnn`` — the same networks with no physical prior, predicting the measured pose from the joint
  encoding alone (ablation; one tracker session).
* ``gp`` — the LM skeleton identified on every pose plus a Gaussian-process residual model
  (:class:`~armcal.learning.gp.ResidualGP`) on its base-frame residuals, ``P = P_t + ΔP``,
  ``R = Exp(δψ)·R_t``; its calibrated 95 % radius is the model's uncertainty.

**Uncertainty.** :meth:`Calibrator.pose_uncertainty` gives, per pose, the radius within which the
measured position (orientation) lies with 95 % probability. For ``gp`` it is the GP's own radius.
For the other methods, asked for with ``uncertainty=True`` (``armcal calibrate`` always asks), a
``ResidualGP`` is fitted on the final model's residuals on poses it did not train on — the
validation split where networks were kept; every pose for the geometric models and a skeleton
identified on every pose, whose few parameters leave their residuals nearly honest — and only
its variance is used (its mean is not applied). Its variance grows away from those poses.

The networks correct the pose in the robot base frame: ``P = P_t + ΔP``, ``R = ΔR·R_t``; the session's
base frame maps the result into the tracker frame. On validation data each branch is kept only if it
beats the skeleton alone significantly: a one-sided Wilcoxon signed-rank test on the paired per-pose
errors at p < KEEP_P_VALUE, on at least MIN_VALIDATION_POSES poses (``kept_`` says which branch,
``validation_["tests"]`` the p-value and n). With fewer validation poses no network is trained and
the model is the LM skeleton identified on every pose. Rows the LM flags as outliers, and rows beyond
NETWORK_OUTLIER_SIGMA robust sigmas of the skeleton residual, are left out of the network stage
(``rejected_rows_``). ``provenance_`` records what the model was fitted on.

:meth:`Calibrator.fit` runs the stages of :mod:`armcal.fitting`, each returning its result, and
sets the fitted state they make (:class:`~armcal.fitting.state.FittedState`) at the end; this
module keeps the entry point, prediction, scoring and the model directory round trip.
"""

from __future__ import annotations

import contextlib
import copy
import time
from pathlib import Path

import numpy as np
import torch

from armcal._threads import limit_threads
from armcal.data.measurements import Measurements
from armcal.data.modelstore import robot_sha256
from armcal.data.uncertainty import point_sigma_mm, uncertainty_column, without_uncertainty
from armcal.errors import ArmcalError, DataError, PooledGroupsError, PoorFitError
from armcal.fitting import (
    FitSpec,
    FittedState,
    JointErrorSelector,
    Predictor,
    UncertaintyFit,
    build_forward,
    check_poses,
    fit_gp_method,
    fit_networks,
    fit_skeleton,
    fit_stack,
    fit_uncertainty,
    fit_without_networks,
    identification_options,
    make_provenance,
    pose_fingerprints,
    read_state,
    write_state,
)
from armcal.fitting.joint_errors import AUTO_MAX_CONDITION, AUTO_MIN_GAIN, KFOLD_FOLDS  # noqa: F401  (read here by users of these thresholds)
from armcal.fitting.rules import KEEP_P_VALUE, MIN_VALIDATION_POSES, NETWORK_OUTLIER_SIGMA, pooled_groups_message, refuse_many_outliers, robust_outliers  # noqa: F401
from armcal.fitting.spec import SETTINGS
from armcal.fitting.stack import STACK_MIN_DOF_RATIO  # noqa: F401
from armcal.fitting.state import ModelFit
from armcal.fitting.uncertainty import UNCERTAINTY_GP, UNCERTAINTY_MAX_POSES, UNCERTAINTY_MIN_POSES, outside_radii  # noqa: F401
from armcal.geometry.metrics import error_report, orientation_errors, position_errors
from armcal.identification.identify import identify
from armcal.learning.encoding import learning_joints
from armcal.learning.forward import JointRegion  # noqa: F401  (tests and users import it from here)
from armcal.methods import GEOMETRIC_METHODS, METHODS, PRIORS
from armcal.model.robot import Robot, load_robot

__all__ = ["Calibrator", "load", "METHODS", "GEOMETRIC_METHODS", "PRIORS", "NoUncertaintyError"]


class NoUncertaintyError(ArmcalError):
    """The model has no uncertainty model (a model directory written before armcal stored one,
    or one calibrated without it)."""


class Calibrator:
    """Calibrate a robot from a measurement campaign.

    Args:
        robot: a :class:`Robot`, a built-in name, a robot file or a model directory.
        method: one of :data:`METHODS`.
        prior: skeleton of the network methods, one of :data:`PRIORS`.
        preset: training preset (``"default"`` or ``"paper"``), see :mod:`armcal.training`.
        params: dict of training hyper-parameters overriding the preset (e.g. a tuning result).
        identification: dict or :class:`IdentificationOptions` for the LM.
        val_fraction: share of the data held out for early stopping and the keep-the-better check.
        seed: seeds the split and the networks; the same seed gives the same model.
        keep_better: keep a network branch only where it beats the skeleton on validation.
        progress: optional ``callable(stage, epoch, max_epochs)``.
        num_threads: torch threads for prediction (None: torch's setting). One is the fastest
            for these small batched operations on a shared CPU and never oversubscribes it.
        uncertainty: fit an uncertainty model for :meth:`pose_uncertainty` (the ``gp`` method
            always has its own); off by default in the library, where it would add a GP fit to
            every fit; ``armcal calibrate`` turns it on.
        gp: dict of :class:`~armcal.learning.gp.ResidualGP` settings (e.g. ``{"cv_folds": 3}``)
            for the ``gp`` method's GP and for the uncertainty model; the seed is the fit's.
        residual_gp: the residual stack (:mod:`armcal.learning.stack`) on top of the ``hybrid``
            (or ``coupled``) model with the LM prior: the networks' pose and the skeleton's, each
            corrected by a GP, averaged with weights chosen on the validation split; it is then
            also the model's uncertainty. ``armcal calibrate`` asks for it (and ``--preset
            paper`` does not); in the library it is off by default, like ``uncertainty``, so that
            a plain fit is the paper's method.
        point_uncertainty: where the data carry a per-point uncertainty (``u95_mm`` or
            ``sigma_mm``, :mod:`armcal.data.uncertainty`), weight the identification by it and
            give it to the residual GPs as per-point noise (True, the default); False ignores it
            (``armcal calibrate --ignore-uncertainty``). ``provenance_["point_uncertainty"]``
            records which, for data that carry it; data without it fit exactly as before.

    Fitted attributes (:class:`~armcal.fitting.state.FittedState` lists them; the same after
    :func:`load` unless said): ``geometric_`` (the skeleton), ``identification_`` (the
    :class:`IdentificationResult` or None; after a load its ``model`` is the loaded skeleton),
    ``robot_`` (the nominal robot loaded for the fit; the identified one after a load),
    ``nominal_robot_`` (the robot file the calibration started from; None only for a model
    directory written before armcal saved it and of no built-in robot), ``orientation_``,
    ``networks_`` (None for geometric methods), ``kept_``, ``history_``, ``region_``,
    ``validation_``, ``train_config_`` (None after a load), ``joint_error_choice_``,
    ``fit_seconds_``, ``rejected_rows_`` (row indices of the fit data left out as outliers),
    ``honest_rows_`` (rows of the fit data the final model did not train on, or None where every
    inlier row is honest; None after a load), ``provenance_`` (None for a model directory
    written before armcal recorded it), ``gp_`` (the ``gp`` method's :class:`ResidualGP`, else
    None), ``stack_`` (the residual stack, else None), ``uncertainty_`` (the model behind
    :meth:`pose_uncertainty`, or None) and ``uncertainty_info_`` (what it was fitted on, or why
    there is none).
    """

    def __init__(self, robot, *, method="hybrid", prior="lm", preset=None, params=None, identification=None, val_fraction=0.15, seed=0, keep_better=True, progress=None, num_threads=1, uncertainty=False, gp=None, residual_gp=False, point_uncertainty=True):
        self.point_uncertainty = point_uncertainty
        self.uncertainty = uncertainty
        self.residual_gp = residual_gp
        self.gp = gp
        self.robot = robot
        self.method = method
        self.prior = prior
        self.preset = preset
        self.params = params
        self.identification = identification
        self.val_fraction = val_fraction
        self.seed = seed
        self.keep_better = keep_better
        self.progress = progress
        self.num_threads = num_threads

    # ------------------------------------------------------------------------------------------
    def fit(self, data: Measurements, *, source: dict | None = None) -> "Calibrator":
        """Fit the model to ``data`` (tracker frame); returns ``self``.

        ``source``: what the caller knows of where the data and the robot came from (e.g.
        ``{"data_file", "data_sha256", "command", "robot_sha256"}``), stored in ``provenance_``
        with what the library records itself (pose count, UTC date, armcal version, a
        fingerprint of the training poses).

        The stages (:mod:`armcal.fitting`), each returning its result: the spec
        (:class:`FitSpec`: settings checked, robot loaded, the one validation split drawn), the
        pose-count check, then the model stage of the method — ``gp``
        (:func:`fit_gp_method`), too few validation poses for networks
        (:func:`fit_without_networks`), a geometric method (:func:`fit_skeleton`) or the
        networks (:func:`fit_networks`), all choosing joint errors through one
        :class:`JointErrorSelector` — then the residual stack (:func:`fit_stack`) or the
        uncertainty model (:func:`fit_uncertainty`); their results make the fitted state
        (:class:`FittedState`), set on the calibrator at the end.
        """
        t0 = time.perf_counter()
        data, used = self._point_uncertainty(data)
        spec = FitSpec.build(data, **{name: getattr(self, name) for name in SETTINGS})
        sha = robot_sha256(self.robot)
        provenance = make_provenance(data, spec.robot, {"robot_sha256": sha} | (source or {}) if sha else source)
        if used is not None:
            provenance["point_uncertainty"] = used
        check_poses(spec, data)
        selector = JointErrorSelector(spec)
        uncertainty = UncertaintyFit(None, None)
        try:
            model = self._fit_model(spec, selector, data)
        except (PoorFitError, PooledGroupsError) as exc:  # name the stations or mounts pooled under one label, where that is why
            found = None if spec.options.get("accept_poor_fit") else pooled_groups_message(data, spec.robot)
            if found is None:
                raise
            raise PoorFitError(found) from exc
        if spec.method == "gp":
            model, uncertainty = model
        refuse_many_outliers(data, spec.robot, model.rejected_rows, bool(spec.options.get("accept_poor_fit")) or spec.keeps_every_row)
        predictor = Predictor.of(spec.method, model.skeleton.geometric, num_threads=spec.num_threads, **model.parts())
        if spec.wants_stack:
            uncertainty = fit_stack(spec, selector, model, predictor, data)
        elif spec.uncertainty and spec.method != "gp":
            uncertainty = fit_uncertainty(spec, model, predictor, data)
        provenance["rejected_file_rows"] = sorted(data.file_row(int(i)) for i in model.rejected_rows)  # the data file's own rows (from 1)
        state = FittedState.assemble(robot=spec.robot, orientation=spec.orientation, model=model, uncertainty=uncertainty, train_config_=spec.train_config, provenance_=provenance, fit_seconds_=time.perf_counter() - t0)
        state.apply(self)
        return self

    @staticmethod
    def _fit_model(spec, selector, data):
        """The model stage of :meth:`fit` for ``spec.method`` (for ``gp``: the model and its
        uncertainty)."""
        if spec.method == "gp":
            return fit_gp_method(spec, selector, data)
        if spec.method in ("hybrid", "coupled") and spec.prior == "lm" and spec.keep_better and spec.n_val < MIN_VALIDATION_POSES:
            return fit_without_networks(spec, selector, data)
        if spec.method in GEOMETRIC_METHODS:
            skeleton = fit_skeleton(spec, selector, data)
            return ModelFit(skeleton, list(skeleton.identification.outliers) if skeleton.identification is not None else [])
        return fit_networks(spec, selector, data)

    def _point_uncertainty(self, data: Measurements) -> tuple[Measurements, dict | None]:
        """The data the fit sees (without their per-point uncertainty when it is ignored) and the
        record of it for ``provenance_`` (None for data that carry none)."""
        if not isinstance(self.point_uncertainty, bool):
            raise ArmcalError(f"point_uncertainty must be true or false, found {self.point_uncertainty!r}")
        sigma = point_sigma_mm(data)
        if sigma is None:
            return data, None
        record = {"column": uncertainty_column(data), "used": self.point_uncertainty,
                  "sigma_mm": {"min": float(sigma.min()), "median": float(np.median(sigma)), "max": float(sigma.max())}}
        return (data if self.point_uncertainty else without_uncertainty(data)), record

    # ------------------------------------------------------------------------------------------
    def _fitted(self):
        if not hasattr(self, "geometric_"):
            raise ArmcalError("this Calibrator is not fitted yet: call fit(data) or load(MODEL_DIR)")

    def check_fitted(self) -> "Calibrator":
        """``self``, fitted; ArmcalError (one line: fit or load first) when it is not."""
        self._fitted()
        return self

    @contextlib.contextmanager
    def inference(self, num_threads: int | None = None):
        """A block of many small calls (a solver's): the networks in eval mode and, with
        ``num_threads``, every call of the calibrator (:meth:`predict_base`,
        :meth:`pose_uncertainty`) on that many torch threads, both restored after the block.
        Each call pins torch to ``self.num_threads``, so a solver that calls it many times on
        another thread count would switch torch's pool at every call (docs/performance-notes.md)."""
        net = getattr(self, "networks_", None)
        was_training = net is not None and net.training
        old = self.num_threads
        if was_training:
            net.eval()
        if num_threads is not None and old is not None:  # None: the calibrator leaves torch's threads alone
            self.num_threads = num_threads
        try:
            yield self
        finally:
            self.num_threads = old
            if was_training:
                net.train(True)

    def forward_module(self) -> torch.nn.Module:
        """The fitted model as one ``torch.nn.Module``: ``module(q (N, 6) rad, tool (N, 4, 4) mm,
        base (N, 4, 4) or None) → (N, 4, 4) T_base_target`` (tracker frame with ``base``),
        float64, differentiable in q. Shared with the calibrator: copy it before changing it."""
        self._fitted()
        return self._forward()

    def _forward(self) -> torch.nn.Module:
        """The forward model of the fitted state (:func:`build_forward`), rebuilt when that state was replaced."""
        held = (self.geometric_, self.geometric_.robot, self.geometric_.joints, self.networks_, self.region_, getattr(self, "gp_", None), getattr(self, "stack_", None))
        state = (held, tuple(sorted((self.kept_ or {}).items())), self.method)
        cached = self.__dict__.get("_forward_cache")
        if cached is None or any(a is not b for a, b in zip(cached[0][0], held)) or cached[0][1:] != state[1:]:
            module = build_forward(self.method, self.geometric_, networks=self.networks_, kept=self.kept_, region=self.region_, gp=getattr(self, "gp_", None), stack=getattr(self, "stack_", None))
            cached = self._forward_cache = (state, module)
        return cached[1]

    def _predictor(self) -> Predictor:
        """The fitted state's :class:`Predictor` on ``self.num_threads`` threads."""
        return Predictor(self._forward(), self.geometric_, self.method, self.num_threads)

    def _joints(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        n = self.geometric_.robot.n_joints
        if q.ndim != 2 or q.shape[1] != n:
            raise DataError(f"joint angles: expected shape (N, {n}) in rad, found {q.shape}")
        return q

    def _predict(self, q: np.ndarray, target=None, session=None, tracker: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(P (N, 3) mm, R (N, 3, 3)) of the forward model, in the base frame or (``tracker``) the
        session's (:meth:`Predictor.pose`)."""
        return self._predictor().pose(q, target, session, tracker=tracker)

    def predict_base(self, q, target=None) -> tuple[np.ndarray, np.ndarray]:
        """Predicted target pose in the robot base frame: (P (N, 3) mm, R (N, 3, 3))."""
        self._fitted()
        return self._predict(self._joints(q), target)

    def predict(self, q, session=None, target=None) -> tuple[np.ndarray, np.ndarray]:
        """Predicted target pose in the measurement frame: (P (N, 3) mm, R (N, 3, 3)) for q (N, 6) rad."""
        self._fitted()
        return self._predict(self._joints(q), target, session, tracker=True)

    def forward_base(self, q: torch.Tensor, target=None) -> torch.Tensor:
        """Differentiable (N, 4, 4) ``T_base_target`` (mm) for joint angles q (N, 6) rad (float64 tensor)."""
        self._fitted()
        n = self.geometric_.robot.n_joints
        if q.ndim != 2 or q.shape[1] != n:
            raise DataError(f"joint angles: expected shape (N, {n}) in rad, found {tuple(q.shape)}")
        return self._forward()(q, self.geometric_.tool_matrices(target, q.shape[0]))

    def score(self, data: Measurements, *, coverage: bool = True) -> dict:
        """The paper's metrics (eq. 8, 9) on ``data``: ``{"n", "position_mm", "orientation_deg"}``;
        ``orientation_deg`` is None on position-only data and for a position-only model (its
        tool orientation was never identified). A model with an uncertainty model adds
        ``coverage95``: ``{"position_mm", "orientation_deg"}``, the share of poses whose error is
        within their 95 % radius (:meth:`pose_uncertainty`); ``coverage=False`` leaves it out
        (in-sample, where it means little, and the radii cost a GP prediction per pose)."""
        P, R = self.predict(data.q, data.session, data.target)
        rep = error_report(data.position, data.rotation, P, R if data.has_orientation and self.orientation_ else None)
        if coverage and self.has_uncertainty:
            self._add_coverage(rep, data, P, R)
        return rep

    def _add_coverage(self, rep: dict, data: Measurements, P: np.ndarray, R: np.ndarray) -> None:
        """Add ``coverage95 = {"position_mm", "orientation_deg"}`` to a :meth:`score` report: the
        share of poses whose error is within their 95 % radius (orientation None where not
        scored). A key of its own: the ``position_mm`` / ``orientation_deg`` entries keep
        exactly the error statistics they always had."""
        u = self.pose_uncertainty(data.q, data.session, data.target)
        cov = {"position_mm": float(np.mean(position_errors(data.position, P) <= u["pos_r95_mm"])) if data.n else float("nan"), "orientation_deg": None}
        if rep.get("orientation_deg") is not None and u["rot_r95_deg"] is not None:
            cov["orientation_deg"] = float(np.mean(orientation_errors(data.rotation, R) <= u["rot_r95_deg"])) if data.n else float("nan")
        rep["coverage95"] = cov

    @property
    def has_uncertainty(self) -> bool:
        """True when :meth:`pose_uncertainty` can answer (the model has an uncertainty model)."""
        self._fitted()
        return getattr(self, "uncertainty_", None) is not None

    def pose_uncertainty(self, q, session=None, target=None, *, orientation: bool = True) -> dict:
        """The model's 95 % uncertainty radii at joint angles q (N, 6) rad.

        Returns:
            ``{"pos_r95_mm": (N,), "rot_r95_deg": (N,) or None}``: the radius within which the
            measured position (mm) and orientation (deg; None for a position-only model) of each
            pose lie with 95 % probability once the model's prediction is applied. For ``gp`` it
            is the GP's calibrated radius; for the other methods, whose uncertainty GP's mean is
            not applied, ``‖GP mean‖ + radius`` (the triangle inequality: a slightly
            conservative bound on the error around the model's prediction). Outside the joint
            region of the fit poses, where nothing validated the model's correction over its
            skeleton, the radius rises to the skeleton's 95 % residual plus that correction
            (fading in over FADE_DEG, as the networks fade out). It depends on
            the joints only (``session`` and ``target`` are accepted for symmetry with
            :meth:`predict`), and grows away from the poses the uncertainty model was fitted on.
            ``orientation=False``: ``rot_r95_deg`` is None and not computed (about half the cost).
        Raises:
            NoUncertaintyError: the model has none (``uncertainty_info_`` says why).
        """
        self._fitted()
        if getattr(self, "uncertainty_", None) is None:
            why = (getattr(self, "uncertainty_info_", None) or {}).get("reason") or "it was calibrated without one (Calibrator(uncertainty=True) or armcal calibrate)"
            raise NoUncertaintyError(f"this model has no uncertainty model: {why}; recalibrate to get pos_r95_mm")
        q = self._joints(q)
        if len(q) == 0:
            return {"pos_r95_mm": np.zeros(0), "rot_r95_deg": None if not (self.orientation_ and orientation) else np.zeros(0)}
        ql = learning_joints(self.geometric_.robot, q)  # the learners' joints (a prismatic joint as its stroke angle)
        with limit_threads(self.num_threads):
            r_pos, r_rot = self.uncertainty_.radius95(ql, orientation=orientation)
            if self.method != "gp" and getattr(self, "stack_", None) is None:  # the GP's mean is the model's remaining bias, not applied: the radius must hold it too
                dP, dpsi = self.uncertainty_.predict(ql)
                r_pos = r_pos + np.linalg.norm(dP, axis=-1)
                r_rot = None if r_rot is None or dpsi is None else r_rot + np.degrees(np.linalg.norm(dpsi, axis=-1))
        r_pos, r_rot = outside_radii(self.uncertainty_info_, self._predictor(), q, target, (np.asarray(r_pos, dtype=np.float64), None if r_rot is None else np.asarray(r_rot, dtype=np.float64)))
        return {"pos_r95_mm": np.asarray(r_pos, dtype=np.float64), "rot_r95_deg": None if r_rot is None or not self.orientation_ else np.asarray(r_rot, dtype=np.float64)}

    @property
    def position_only_(self) -> bool:
        """True when the model was fitted on positions only: it predicts no meaningful orientation."""
        self._fitted()
        return not self.orientation_

    def pose_errors(self, data: Measurements) -> dict:
        """Per-pose errors on ``data``: ``{"position_mm": (N,), "orientation_deg": (N,) or None,
        "outlier": (N,) bool}``; ``outlier`` marks poses beyond NETWORK_OUTLIER_SIGMA robust sigmas
        of these errors (position, or orientation when scored)."""
        P, R = self.predict(data.q, data.session, data.target)
        ep = position_errors(data.position, P)
        eo = orientation_errors(data.rotation, R) if data.has_orientation and self.orientation_ else None
        flag = robust_outliers(ep) | (robust_outliers(eo) if eo is not None else False)
        return {"position_mm": ep, "orientation_deg": eo, "outlier": flag}

    def training_overlap(self, data: Measurements) -> int | None:
        """How many poses of ``data`` are training poses (same joints to 1e-6 rad), or None for a
        model saved without the fingerprints."""
        seen = set((getattr(self, "provenance_", None) or {}).get("training_poses") or [])
        if not seen:
            return None
        return sum(h in seen for h in pose_fingerprints(data.q))

    def rejected_in_fit(self, data: Measurements) -> np.ndarray | None:
        """(N,) bool: the rows of ``data`` whose pose (joints to 1e-6 rad) is one the calibration
        rejected as an outlier, or None for a model saved without the training fingerprints."""
        prov = getattr(self, "provenance_", None) or {}
        seen = prov.get("training_poses")
        if not seen:
            return None
        bad = {seen[int(i)] for i in self.rejected_rows_ or [] if int(i) < len(seen)}
        return np.asarray([h in bad for h in pose_fingerprints(data.q)], dtype=bool)

    def refit_base(self, data: Measurements) -> "Calibrator":
        """A copy whose base frames are registered on ``data`` (a new tracker placement)."""
        self._fitted()
        new = copy.copy(self)
        data = self._point_uncertainty(data)[0]
        res = identify(data, self.geometric_, "base", identification_options(self.identification)[0])
        new.geometric_ = self.geometric_.copy()
        new.geometric_.bases = res.model.bases
        return new

    def nominal_robot(self, robot=None) -> Robot:
        """The controller's nominal robot: ``robot`` if given (a :class:`Robot`, built-in name or
        robot file), else the robot this model was calibrated from (``nominal_robot_``); for a model
        directory written before armcal saved it, the built-in robot of the model's name."""
        if robot is not None:
            return load_robot(robot)
        self._fitted()
        if self.nominal_robot_ is None:
            raise ArmcalError(
                f"the model's nominal robot {self.geometric_.robot.name!r} is not a built-in robot and this model directory predates "
                "nominal_robot.toml: pass the nominal robot file (nominal_robot=, armcal compensate --robot FILE)"
            )
        return self.nominal_robot_

    # ------------------------------------------------------------------------------------------
    def save(self, path, *, heldout: dict | None = None, provenance: dict | None = None) -> Path:
        """Write the model directory (see :mod:`armcal.modelstore`); ``heldout``: optional
        held-out scores stored as ``model.json``'s ``heldout`` entry; ``provenance``: entries
        added to (or replacing) those recorded by :meth:`fit` (``model.json``'s ``provenance``)."""
        self._fitted()
        return write_state(path, FittedState.of(self), {"method": self.method, "prior": self.prior, "seed": self.seed}, heldout=heldout, provenance=provenance)


def load(path) -> Calibrator:
    """A fitted :class:`Calibrator` from a model directory; ModelFileError if it is unusable."""
    settings, state = read_state(path)
    cal = Calibrator(settings.pop("robot"), **settings)
    state.apply(cal)
    return cal
