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
"""

from __future__ import annotations

import contextlib
import copy
import datetime
import hashlib
import time
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import torch

from armcal._threads import limit_threads
from armcal.errors import ArmcalError, DataError, ModelFileError
from armcal.model.geometric import GeometricModel
from armcal.identification.identify import IdentificationOptions, IdentificationResult, ParameterInfo, Status, identify
from armcal.data.checks import check_enough_poses
from armcal.data.measurements import Measurements, pose_folds, split_rows
from armcal.methods import GEOMETRIC_METHODS, METHODS, NETWORK_METHODS, PRIORS
from armcal._version import __version__
from armcal.geometry.metrics import error_report, orientation_errors, position_errors
from armcal.data.modelstore import UNCERTAINTY_FILE, read_model_dir, read_nominal_robot, read_uncertainty_arrays, robot_sha256, write_model_dir
from armcal.model.robot import Robot, builtin_robots, load_robot, robot_to_toml
from armcal.learning.forward import FEW_POSES, HybridForward, JointRegion
from armcal.learning.gp import GP_METHOD, ResidualGP
from armcal.learning.stack import ResidualStack
from armcal.geometry.rotations import make_pose, rotation_error, so3_exp

__all__ = ["Calibrator", "load", "METHODS", "GEOMETRIC_METHODS", "PRIORS", "NoUncertaintyError"]

_CHUNK = 4096  # poses per forward call: the float64 encoding (3 MB) stays in cache; 16384 was ~20 % slower on 1 and 2 threads
_GP_CHUNK = 2048  # the gp method's prediction holds a (chunk × training poses) kernel: ~50 MB at 3,000 poses
UNCERTAINTY_MAX_POSES = 500
"""The uncertainty model of a non-gp method is fitted on at most this many (seeded, random) honest
poses — all of the demo's 464 validation poses. Its cost grows as n³: on the loaded 2-core machine
the GP took ~15 s on 464 poses with the marginal likelihood on all of them, ~27 s on 3,000 with it
on 300, against a 24 s hybrid fit."""
UNCERTAINTY_GP = {"max_exact": 200, "max_iter": 50}
"""ResidualGP settings of the uncertainty model (``gp=`` overrides them): hyper-parameters on a
seeded subset of 200 poses by 50 L-BFGS iterations, the posterior and its K-fold calibration on
all: ~4 s on 464 poses on the loaded machine, where all 464 and 100 iterations took ~15 s; 2.6 s
on the demo's 500 (of 3,094) poses, in a 13.9 s hybrid fit, with a test run beside it."""
STACK_MIN_DOF_RATIO = 100  # a skeleton-only stack compares against K-fold skeleton residuals below this many residual values per parameter
KFOLD_FOLDS = 5  # folds of the K-fold joint-error choice on small campaigns and of the skeleton's honest residuals
UNCERTAINTY_MIN_POSES = 20  # fewer honest poses give no uncertainty model (its K-fold calibration needs some)


class NoUncertaintyError(ArmcalError):
    """The model has no uncertainty model (a model directory written before armcal stored one,
    or one calibrated without it)."""
AUTO_MAX_CONDITION = 1e3  # a joint-error model must be at least this well conditioned to be chosen
AUTO_MIN_GAIN = 0.05  # … and improve the validation RMSE by this share


def _frames_numpy(frames: dict, label, resolve, n: int) -> np.ndarray:
    """The (4, 4) frame when every row names one (None: the model's first, as ``resolve`` reads
    it), else the (N, 4, 4) stack of the rows' frames; ``resolve(label, n)`` maps row labels to names."""
    if label is None:
        return np.asarray(next(iter(frames.values())), dtype=np.float64)
    labels = resolve(label, n)
    if len(labels) and all(x == labels[0] for x in labels):
        return np.asarray(frames[labels[0]], dtype=np.float64)
    return np.asarray([frames[x] for x in labels], dtype=np.float64).reshape(-1, 4, 4)


MIN_VALIDATION_POSES = 20
"""A network branch is kept on at least this many validation poses. Below ~20 pairs the
Wilcoxon test has almost no power (its smallest one-sided p-value is 2⁻ⁿ, and a few lucky poses
decide it), while the networks have thousands of weights: 8 validation poses kept networks that
were worse than LM on 555 held-out Series C poses."""
KEEP_P_VALUE = 0.01
"""One-sided Wilcoxon signed-rank level (skeleton errors greater than the networks'). Stricter than
0.05 because the costs are lopsided: a branch kept by chance makes the model worse than its
skeleton on new poses (at 0.05, 400 Series C poses kept one that lost 2 µm held out), one dropped
by chance costs a few µm, and the gains of full campaigns test at p far below 1e-6."""
NETWORK_OUTLIER_SIGMA = 8.0  # rows beyond this many robust (MAD) sigmas of the skeleton residual


def _wilcoxon_greater(e_ref: np.ndarray, e_new: np.ndarray) -> float:
    """One-sided Wilcoxon signed-rank p-value that the paired errors ``e_ref`` exceed ``e_new``."""
    from scipy.stats import wilcoxon

    return float(wilcoxon(e_ref, e_new, alternative="greater").pvalue) if len(e_ref) and np.any(e_ref != e_new) else 1.0


def _significant(e_ref: np.ndarray, e_new: np.ndarray) -> bool:
    """``e_new`` (per-pose errors) is significantly lower than ``e_ref`` on enough poses."""
    return len(e_ref) >= MIN_VALIDATION_POSES and _wilcoxon_greater(e_ref, e_new) < KEEP_P_VALUE


_GENERIC_POSES = 128  # a campaign this large has enough poses for any method (60 unknowns at most)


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


def robust_outliers(e: np.ndarray, sigma: float = NETWORK_OUTLIER_SIGMA) -> np.ndarray:
    """Mask of the errors ``e`` (N,) beyond ``sigma`` robust sigmas (1.4826 · MAD) of their median."""
    e = np.asarray(e, dtype=np.float64)
    if len(e) == 0:
        return np.zeros(0, dtype=bool)
    med = np.median(e)
    mad = 1.4826 * np.median(np.abs(e - med))
    return (e - med) > sigma * mad if mad > 0 else np.zeros(len(e), dtype=bool)


def _inliers(s, flagged: set) -> np.ndarray:
    """Rows of a ResidualSet kept for the networks: not flagged by the LM (indices into this
    set) and within NETWORK_OUTLIER_SIGMA robust sigmas of the skeleton position residual."""
    keep = ~robust_outliers(np.linalg.norm(s.P_meas - s.P_skel, axis=-1))
    if flagged:
        keep[[i for i in flagged if i < len(keep)]] = False
    return keep


def _subset(s, keep: np.ndarray):
    pick = lambda a: None if a is None else a[keep]  # noqa: E731
    return type(s)(s.q[keep], s.P_skel[keep], pick(s.R_skel), s.P_meas[keep], pick(s.R_meas))


def _branch_tests(va, Ph, Rh) -> dict:
    """Per branch, whether the networks beat the skeleton on the validation poses: a one-sided
    Wilcoxon signed-rank test on the paired per-pose errors (skeleton > networks) at
    KEEP_P_VALUE, on at least MIN_VALIDATION_POSES poses, and a lower RMSE."""
    pairs = {"position": (position_errors(va.P_meas, va.P_skel), position_errors(va.P_meas, Ph))}
    if va.R_meas is not None:
        pairs["orientation"] = (orientation_errors(va.R_meas, va.R_skel), orientation_errors(va.R_meas, Rh))
    out = {}
    for branch, (e_skel, e_net) in pairs.items():
        n = len(e_skel)
        p = _wilcoxon_greater(e_skel, e_net)
        better = float(np.sqrt(np.mean(e_net**2))) < float(np.sqrt(np.mean(e_skel**2))) if n else False
        kept = bool(better and n >= MIN_VALIDATION_POSES and p < KEEP_P_VALUE)
        why = "significant" if kept else (f"only {n} validation poses (needs {MIN_VALIDATION_POSES})" if n < MIN_VALIDATION_POSES else ("not better" if not better else f"p = {p:.3g} ≥ {KEEP_P_VALUE}"))
        out[branch] = {"test": "wilcoxon signed-rank, one-sided (skeleton > networks)", "p_value": p, "n": int(n), "kept": kept, "reason": why}
    return out


def pose_fingerprints(q: np.ndarray) -> list[str]:
    """One 16-hex-digit hash per joint vector (rad, rounded to 1e-6 rad): a compact record of the
    training poses, to tell later whether scored poses were seen in training."""
    q = np.round(np.asarray(q, dtype=np.float64), 6) + 0.0  # + 0.0: -0.0 and 0.0 hash alike
    return [hashlib.blake2b(row.tobytes(), digest_size=8).hexdigest() for row in np.ascontiguousarray(q)]


def make_provenance(data: Measurements, robot: Robot, source: dict | None = None) -> dict:
    """What a model was fitted on: the caller's ``source`` entries (data file, its SHA-256, the
    command line, the robot file's SHA-256) and the pose count, UTC date, armcal version, the
    hash of the robot as TOML text (unless given: :meth:`Calibrator.fit` gives the robot file's or
    the built-in's) and the training-pose fingerprints."""
    prov = {
        "data_file": data.source,
        "n_poses": int(data.n),
        "position_only": not data.has_orientation,
        "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "armcal_version": __version__,
        "robot_sha256": hashlib.sha256(robot_to_toml(robot).encode()).hexdigest(),
    }
    prov.update(source or {})
    prov["training_poses"] = pose_fingerprints(data.q)
    return prov


class _GPForward(torch.nn.Module):
    """The ``gp`` method's forward pass: the skeleton's pose (:class:`HybridForward` without
    networks) corrected by the GP's mean residual, ``P = P_t + ΔP`` (mm), ``R = Exp(δψ)·R_t``,
    then optionally the session's base frame; differentiable in q (float64). Not TorchScript-able."""

    def __init__(self, skeleton: HybridForward, gp: ResidualGP):
        super().__init__()
        self.skeleton = skeleton
        self.gp = gp

    def __prepare_scriptable__(self):  # torch.jit.script calls this first: one clear line instead of a TorchScript traceback
        raise ArmcalError("a gp model has no TorchScript form (its GP runs in Python): export urdf, toml or dh-table (the skeleton), or use the model directory")

    def forward(self, q: torch.Tensor, tool: torch.Tensor, base: torch.Tensor | None = None) -> torch.Tensor:
        P, R = self.skeleton.skeleton_pose(q, tool)
        dP, dpsi = self.gp.predict_torch(q)
        P = P + dP.to(P.dtype)
        if dpsi is not None:
            R = so3_exp(dpsi.to(R.dtype)) @ R
        T = make_pose(R, P)
        return T if base is None else base @ T


class _StackForward(torch.nn.Module):
    """The forward pass of a model with a residual stack: the skeleton's and the networks' poses
    (:class:`HybridForward`) combined by the stack's GP means (:class:`StackMeans`), then
    optionally the session's base frame;
    differentiable in q (float64) and TorchScript-able (the export scripts it)."""

    def __init__(self, hybrid: HybridForward, stack: ResidualStack):
        super().__init__()
        self.hybrid = hybrid
        self.means = stack.module()

    def skeleton_pose(self, q: torch.Tensor, tool: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.hybrid.skeleton_pose(q, tool)

    def pose_numpy(self, q: np.ndarray, tool: np.ndarray, base: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """The few-pose NumPy twin of :meth:`forward` as ``(P (N, 3) mm, R (N, 3, 3))``: the
        hybrid's NumPy pass (:meth:`HybridForward.pose_numpy`, None where it does not apply)
        combined by :meth:`StackMeans.forward_numpy`."""
        parts = self.hybrid.pose_numpy(q, tool, with_skeleton=True)
        if parts is None:
            return None
        P, R = self.means.forward_numpy(q, *parts)
        if base is not None:
            Rb = base[..., :3, :3]
            P, R = (Rb @ P[..., None])[..., 0] + base[..., :3, 3], Rb @ R
        return np.ascontiguousarray(P), np.ascontiguousarray(R)

    def forward(self, q: torch.Tensor, tool: torch.Tensor, base: torch.Tensor | None = None) -> torch.Tensor:
        P_t, R_t = self.hybrid.skeleton_pose(q, tool)
        T_n = self.hybrid(q, tool, None)
        P, R = self.means(q, P_t, R_t, T_n[..., :3, 3].to(P_t.dtype), T_n[..., :3, :3].to(R_t.dtype))
        T = make_pose(R, P)
        if base is None:
            return T
        return base @ T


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
            always has its own); off by default in the library, where a fit should stay as fast
            as it was; ``armcal calibrate`` turns it on.
        gp: dict of :class:`~armcal.learning.gp.ResidualGP` settings (e.g. ``{"cv_folds": 3}``)
            for the ``gp`` method's GP and for the uncertainty model; the seed is the fit's.
        residual_gp: the residual stack (:mod:`armcal.learning.stack`) on top of the ``hybrid``
            (or ``coupled``) model with the LM prior: the networks' pose and the skeleton's, each
            corrected by a GP, averaged with weights chosen on the validation split; it is then
            also the model's uncertainty. ``armcal calibrate`` asks for it (and ``--preset
            paper`` does not); in the library it is off by default, like ``uncertainty``, so that
            a plain fit stays the paper's method and as fast as it was.

    Fitted attributes (the same after :func:`load`): ``geometric_`` (the skeleton),
    ``identification_`` (the :class:`IdentificationResult` or None; after a load its ``model`` is
    the loaded skeleton), ``nominal_robot_`` (the robot file the calibration started from; None
    only for a model directory written before armcal saved it and of no built-in robot),
    ``networks_`` (None for geometric methods), ``kept_``, ``history_``, ``validation_``,
    ``fit_seconds_``, ``rejected_rows_`` (row indices of the fit data left out as outliers),
    ``provenance_`` (None for a model directory written before armcal recorded it),
    ``gp_`` (the ``gp`` method's :class:`ResidualGP`, else None), ``uncertainty_`` (the
    :class:`ResidualGP` behind :meth:`pose_uncertainty`, or None) and ``uncertainty_info_``
    (what it was fitted on, or why there is none).
    """

    def __init__(self, robot, *, method="hybrid", prior="lm", preset=None, params=None, identification=None, val_fraction=0.15, seed=0, keep_better=True, progress=None, num_threads=1, uncertainty=False, gp=None, residual_gp=False):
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
    def _check(self):
        if self.method not in METHODS:
            raise ArmcalError(f"unknown method {self.method!r}: expected one of {', '.join(METHODS)}")
        if self.prior not in PRIORS:
            raise ArmcalError(f"unknown prior {self.prior!r}: expected one of {', '.join(PRIORS)}")
        if not (0.0 < float(self.val_fraction) < 0.5):
            raise ArmcalError(f"val_fraction must be in (0, 0.5), found {self.val_fraction}")

    def _ident_options(self) -> tuple[dict, str | None]:
        """The identification options without ``joint_errors``, and the ``joint_errors`` choice
        (None when not given). ``"auto"`` is a Calibrator-level choice, resolved here before
        anything reaches :class:`IdentificationOptions` (which knows only the concrete kinds)."""
        opts = self.identification
        if isinstance(opts, IdentificationOptions):
            opts = asdict(opts)
        opts = dict(opts or {})
        return opts, opts.pop("joint_errors", None)

    def _skeleton(self, robot: Robot, meas: Measurements, val: Measurements | None = None) -> tuple[GeometricModel, IdentificationResult | None]:
        if self.method == "dnn":
            eye = np.eye(4)
            return GeometricModel(robot, {s: eye.copy() for s in meas.sessions[:1]}, {t: eye.copy() for t in meas.targets[:1]}), None
        opts, joint_errors = self._ident_options()
        if self.method in GEOMETRIC_METHODS or self.method == "gp":
            if joint_errors == "auto":
                if self.method not in ("lm", "gp"):
                    raise ArmcalError(f"joint_errors 'auto' chooses the joint errors of the LM skeleton: use it with --method lm, gp or hybrid (not {self.method}), or give none, harmonics, gravity or all")
                res = self._kfold_joint_errors(robot, meas, None)  # no validation split here: K-fold on every pose
                return res.model, res
            kind = "lm" if self.method == "gp" else self.method
            res = identify(meas, robot, kind, opts if joint_errors is None else {**opts, "joint_errors": joint_errors})
            return res.model, res
        if self.prior == "nominal":
            return GeometricModel.nominal(robot, meas.sessions, meas.targets), None
        if self.prior == "frames":
            res = identify(meas, robot, "frames", opts)
            return res.model, res
        if joint_errors not in (None, "auto"):
            res = identify(meas, robot, "lm", {**opts, "joint_errors": joint_errors})
            return res.model, res
        if val is None or val.n < MIN_VALIDATION_POSES:  # networks trained anyway (keep_better=False): K-fold on the training split
            res = self._kfold_joint_errors(robot, meas, 0 if val is None else val.n)
            return res.model, res
        return self._auto_joint_errors(robot, meas, val, opts)

    def _auto_joint_errors(self, robot, train, val, opts) -> tuple[GeometricModel, IdentificationResult]:
        """The LM skeleton with the joint-error model that the validation split supports (the
        rules of :meth:`_choose_joint_errors`, on the validation poses' errors)."""
        fits, failed = {}, {}
        for kind in self._joint_error_candidates(fits):
            res = self._candidate_fit(train, robot, opts, kind, failed)
            if res is not None:
                fits[kind] = (res, position_errors(val.position, res.model.pose(val.q, val.session, val.target)[0]))
        best = self._choose_joint_errors(fits, "validation_rmse_mm", failed)
        return fits[best][0].model, fits[best][0]

    @staticmethod
    def _candidate_fit(data, robot, opts, kind: str, failed: dict) -> IdentificationResult | None:
        """The LM skeleton with joint-error model ``kind``, or None where a kind beyond ``none``
        does not converge or fit (its reason goes into ``failed``): a candidate of the automatic
        choice that fails is not chosen, it does not end the calibration. On 1,941 position-only
        Series C poses ``all`` stopped at the iteration limit (the harmonics were barely
        identifiable without orientation) and took the whole default calibration with it."""
        try:
            return identify(data, robot, "lm", {**opts, "joint_errors": kind})
        except ArmcalError as exc:
            if kind == "none":
                raise
            failed[kind] = {"failed": str(exc)}
            return None

    @staticmethod
    def _joint_error_candidates(fits: dict):
        """The joint-error kinds tried, in order: none, all (harmonics + gravity), and gravity alone
        only when ``all`` (once tried) is too ill-conditioned to be chosen, or failed."""
        yield "none"
        yield "all"
        if "all" not in fits or fits["all"][0].condition_number > AUTO_MAX_CONDITION:
            yield "gravity"

    def _choose_joint_errors(self, fits: dict, label: str, extra: dict | None = None) -> str:
        """The kind among ``fits`` (kind → (identification, honest per-pose position errors mm)) to
        take, recorded in ``joint_error_choice_``. A joint-error model is taken only if it is well
        conditioned (condition number below AUTO_MAX_CONDITION: harmonics fitted on a small arc of
        a joint extrapolate badly) and lowers the honest position RMSE by at least AUTO_MIN_GAIN,
        significantly (the test that keeps a network branch: :func:`_significant`); else none.
        Errors of None: a kind not scored (too ill-conditioned to be worth it, or not identifiable
        on a fold)."""
        rmse = {k: None if e is None else float(np.sqrt(np.mean(e**2))) for k, (_, e) in fits.items()}
        best = "none"
        for kind in ("all", "gravity"):
            if kind in fits and rmse[kind] is not None and fits[kind][0].condition_number <= AUTO_MAX_CONDITION and rmse[kind] < (1.0 - AUTO_MIN_GAIN) * rmse[best] and _significant(fits[best][1], fits[kind][1]):
                best = kind
        self.joint_error_choice_ = {k: {label: rmse[k], "condition_number": fits[k][0].condition_number} for k in fits} | (extra or {}) | {"chosen": best}
        return best

    def _kfold_joint_errors(self, robot: Robot, data: Measurements, n_val: int | None) -> IdentificationResult:
        """The joint-error model chosen by K-fold cross-validation on every pose, for a campaign
        too small for a validation split (``n_val`` poses) or a method without one (``n_val``
        None: ``lm`` and ``gp`` with ``joint_errors="auto"``): every pose's error from the
        skeleton identified on the other folds, each kind on the same folds (paired), then the
        rules of :meth:`_choose_joint_errors`. Returns the chosen kind's identification on every
        pose (none, when the campaign is too small to cross-validate).

        On the virtual TX2-90L, 25 random poses fit gear errors and compliance (``all``) to
        0.04-0.06 mm where the plain DH model is at 0.17-0.24 mm; on small real UR10 campaigns
        ``all`` is ill-conditioned and gravity alone gains nothing, so none stays."""
        opts = self._ident_options()[0]
        why = f"only {n_val} validation poses (needs {MIN_VALIDATION_POSES})" if n_val is not None else f"method {self.method}"
        if data.n < MIN_VALIDATION_POSES:
            self.joint_error_choice_ = {"chosen": "none", "reason": f"{why}; only {data.n} poses for a K-fold choice (needs {MIN_VALIDATION_POSES})"}
            return identify(data, robot, "lm", {**opts, "joint_errors": "none"})
        fits, failed = {}, {}
        for kind in self._joint_error_candidates(fits):
            res = self._candidate_fit(data, robot, opts, kind, failed)
            if res is None:
                continue
            held = self._kfold_residuals(data, kind) if kind == "none" or res.condition_number <= AUTO_MAX_CONDITION else None
            fits[kind] = (res, None if held is None else held["honest"])
        if fits["none"][1] is None:
            self.joint_error_choice_ = {"chosen": "none", "reason": f"{why}; a fold of {data.n} poses is too small to identify the skeleton"}
            return fits["none"][0]
        best = self._choose_joint_errors(fits, "cv_rmse_mm", failed | {"folds": KFOLD_FOLDS, "reason": f"{why}: chosen by {KFOLD_FOLDS}-fold cross-validation on all {data.n} poses"})
        return fits[best][0]

    def _skeleton_base(self, q, target) -> tuple[np.ndarray, np.ndarray]:
        n = len(q)
        if self.method == "dnn":
            return np.zeros((n, 3)), np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        with torch.inference_mode():
            T = self.geometric_.base_target(q, target).numpy()
        return T[:, :3, 3], T[:, :3, :3]

    def fit(self, data: Measurements, *, source: dict | None = None) -> "Calibrator":
        """Fit the model to ``data`` (tracker frame); returns ``self``.

        ``source``: what the caller knows of where the data and the robot came from (e.g.
        ``{"data_file", "data_sha256", "command", "robot_sha256"}``), stored in ``provenance_``
        with what the library records itself (pose count, UTC date, armcal version, a
        fingerprint of the training poses)."""
        self._check()
        t0 = time.perf_counter()
        robot = load_robot(self.robot)
        self.robot_ = robot
        self.nominal_robot_ = robot
        self.orientation_ = data.has_orientation
        self.networks_ = None
        self.region_ = None
        self.joint_error_choice_ = None
        self._kfold_cache = {}
        self.history_ = None
        self.kept_ = {}
        self.validation_ = None
        self.train_config_ = None
        self.rejected_rows_ = []
        self.gp_ = None
        self.stack_ = None
        self.uncertainty_ = None
        self.uncertainty_info_ = None
        self._honest_rows = None  # rows of data the final model did not train on (the validation split), or None: every inlier row
        self.provenance_ = make_provenance(data, robot, {"robot_sha256": robot_sha256(self.robot)} | (source or {}) if robot_sha256(self.robot) else source)
        self._check_enough_poses(robot, data)
        n_val = len(split_rows(data.q, (1.0 - self.val_fraction, self.val_fraction), self.seed)[1])  # as Measurements.split draws it
        if self.method == "gp":
            self._fit_gp(robot, data)
        elif self.method in ("hybrid", "coupled") and self.prior == "lm" and self.keep_better and n_val < MIN_VALIDATION_POSES:
            self._skeleton_only(robot, data, n_val)
        elif self.method in GEOMETRIC_METHODS:
            self.geometric_, self.identification_ = self._skeleton(robot, data)
            self.rejected_rows_ = list(self.identification_.outliers) if self.identification_ is not None else []
        else:
            self._fit_networks(robot, data)
        if self._wants_stack():
            self._fit_stack(data)
        elif self.uncertainty and self.method != "gp":
            self._fit_uncertainty(data)
        self.fit_seconds_ = time.perf_counter() - t0
        return self

    def _gp_model(self, defaults: dict | None = None) -> ResidualGP:
        """A new :class:`ResidualGP` with ``defaults``, the user's settings (``gp=``) and the fit's seed."""
        settings = dict(defaults or {}) | dict(self.gp or {})
        settings.setdefault("seed", int(self.seed))
        try:
            return ResidualGP(**settings)
        except TypeError as exc:
            raise ArmcalError(f"gp settings: {exc}") from None

    def _base_residuals(self, data: Measurements, P: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Base-frame residuals of predictions (P (N, 3) mm, R (N, 3, 3)) against ``data``:
        ``dP = P_meas_base − P`` (mm) and ``dpsi = rotation_error(R_meas_base, R)`` (rad, None
        on position-only data)."""
        if self.method == "dnn":
            P_mb, R_mb = data.position, data.rotation
        else:
            P_mb, R_mb = self.geometric_.to_base(data.position, data.rotation, data.session)
        dpsi = None
        if data.has_orientation and R_mb is not None:
            dpsi = rotation_error(torch.as_tensor(R_mb, dtype=torch.float64), torch.as_tensor(R, dtype=torch.float64)).numpy()
        return P_mb - P, dpsi

    def _fit_gp(self, robot: Robot, data: Measurements) -> None:
        """The gp method: the LM skeleton on every pose, then the GP on its base-frame residuals
        of the rows that are not outliers (LM-flagged, or beyond NETWORK_OUTLIER_SIGMA robust
        sigmas of the skeleton's position residual)."""
        self.geometric_, self.identification_ = self._skeleton(robot, data)
        Pt, Rt = self._skeleton_base(data.q, data.target)
        dP, dpsi = self._base_residuals(data, Pt, Rt)
        keep = ~robust_outliers(np.linalg.norm(dP, axis=-1))
        if self._ident_options()[0].get("outliers") == "keep":
            keep[:] = True
        else:
            keep[list(self.identification_.outliers)] = False
        self.rejected_rows_ = [int(i) for i in np.flatnonzero(~keep)]
        self.kept_ = {"position": "gp", "orientation": "gp" if data.has_orientation else None}
        self.gp_ = self._gp_model(GP_METHOD).fit(data.q[keep], dP[keep], None if dpsi is None else dpsi[keep])
        self.uncertainty_ = self.gp_
        self.uncertainty_info_ = {"model": "residual_gp", "fitted_on": "the gp method's own GP (its training poses, K-fold calibrated)", "n_poses": int(keep.sum()), "mean_applied": True}
        self.uncertainty_info_ |= self._outside_entry(data.q, data.subset(keep))

    def _wants_stack(self) -> bool:
        return bool(self.residual_gp) and self.method in ("hybrid", "coupled") and self.prior == "lm"

    def _fit_stack(self, data: Measurements) -> None:
        """The residual stack (:class:`ResidualStack`) on the rows that are not outliers: the
        networks member on the final model's residuals (when a branch was kept), the skeleton
        member on the skeleton's; weights and radius scale on the validation rows. It replaces
        the uncertainty model (its mean is applied)."""
        out = set(self.rejected_rows_ or [])
        rows = np.array([i for i in range(data.n) if i not in out], dtype=int)
        part = data.subset(rows)
        Pt, Rt = self._skeleton_base(part.q, part.target)
        skel = self._base_residuals(part, Pt, Rt)
        networks = self.networks_ is not None and any(v == "network" for v in (self.kept_ or {}).values()) and self._honest_rows is not None
        model, honest = None, None
        if networks:
            P, R = self._predict(part.q, part.target)
            model = self._base_residuals(part, P, R)
            honest = np.flatnonzero(np.isin(rows, np.asarray(self._honest_rows, dtype=int)))
        if not self.orientation_:
            skel, model = (skel[0], None), None if model is None else (model[0], None)
        if len(rows) < UNCERTAINTY_MIN_POSES or (networks and len(honest) < UNCERTAINTY_MIN_POSES):
            self.uncertainty_info_ = {"model": None, "reason": f"only {len(rows)} poses ({0 if honest is None else len(honest)} honest) for the residual stack (needs {UNCERTAINTY_MIN_POSES})"}
            return
        skel_honest = None if networks else self._kfold_skeleton_residuals(part)
        with limit_threads(self.num_threads, blas=True):
            folds = None if skel_honest is None else (skel_honest["fold"], skel_honest["dP"], skel_honest["dpsi"])
            self.stack_ = ResidualStack(seed=self.seed, gp=self.gp).fit(part.q, model, skel, honest, skeleton_folds=folds)
        self._forward_cache = None
        self.uncertainty_ = self.stack_
        where = "validation split (not trained on by the networks), K-fold" if networks else "every pose, K-fold"
        self.uncertainty_info_ = {"model": "residual_stack", "fitted_on": where, "n_poses": int(len(rows)), "n_scale": self.stack_.n_scale_, "weight": self.stack_.weight_, "applied": self.stack_.applied_, "mean_applied": any(self.stack_.applied_.values())}
        self.uncertainty_info_ |= self._outside_entry(data.q, part)

    def _kfold_skeleton_residuals(self, part: Measurements):
        """The K-fold skeletons' base-frame residuals on ``part`` (:meth:`_kfold_residuals`, with
        the skeleton's joint-error model) when its in-sample residuals would flatter it, i.e. when
        it has more than one parameter per STACK_MIN_DOF_RATIO residual values; else None (its
        own residuals are fair)."""
        ident = self.identification_
        if ident is None or part.n * (6 if self.orientation_ else 3) >= STACK_MIN_DOF_RATIO * max(int(ident.n_identified), 1):
            return None
        opts, joint_errors = self._ident_options()
        chosen = (self.joint_error_choice_ or {}).get("chosen") or (joint_errors if joint_errors not in (None, "auto") else "none")
        return self._kfold_residuals(part, chosen)

    def _kfold_residuals(self, part: Measurements, kind: str) -> dict | None:
        """The LM skeleton with joint errors ``kind`` (same options) identified KFOLD_FOLDS times
        on ``part``, each time without one fold (folds seeded by the fit's seed, so every kind and
        the stack see the same ones): ``{"fold": (N,), "dP": (K, N, 3) mm, "dpsi": (K, N, 3) rad or
        None}``, skeleton k's base-frame residuals at every row, and ``"honest"``: (N,) norms of
        each row's own fold's position residual (the skeleton not identified on it). None when a
        fold is too small to identify the skeleton. Kept per kind and campaign, so that the
        joint-error choice and the stack share them."""
        cache = self.__dict__.setdefault("_kfold_cache", {})
        hit = cache.get(kind)
        if hit is not None and hit[0].shape == part.q.shape and np.array_equal(hit[0], part.q) and np.array_equal(hit[1], part.position):
            return hit[2]
        opts = self._ident_options()[0]
        fold = pose_folds(part.q, KFOLD_FOLDS, self.seed)  # a pose measured more than once: all its rows in one fold
        dP = np.zeros((KFOLD_FOLDS, part.n, 3))
        dpsi = np.zeros((KFOLD_FOLDS, part.n, 3)) if self.orientation_ and part.has_orientation else None
        out = {"fold": fold, "dP": dP, "dpsi": dpsi}
        try:
            for f in range(KFOLD_FOLDS):
                model = identify(part.subset(np.flatnonzero(fold != f)), self.robot_, "lm", {**opts, "joint_errors": kind}).model
                P_mb, R_mb = model.to_base(part.position, part.rotation, part.session)
                T = model.base_target(part.q, part.target).numpy()
                dP[f] = P_mb - T[:, :3, 3]
                if dpsi is not None:
                    dpsi[f] = rotation_error(torch.as_tensor(R_mb), torch.as_tensor(T[:, :3, :3])).numpy()
        except ArmcalError:  # a fold too small to identify the skeleton, or without a session
            out = None
        if out is not None:
            out["honest"] = np.linalg.norm(dP[fold, np.arange(part.n)], axis=-1)
        cache[kind] = (part.q.copy(), part.position.copy(), out)
        return out

    def _fit_uncertainty(self, data: Measurements) -> None:
        """The uncertainty model of a non-gp method: a :class:`ResidualGP` on the final model's
        base-frame residuals on poses it did not train on (``_honest_rows``: the validation split
        where networks were kept), else on every row that is not an outlier; at most
        UNCERTAINTY_MAX_POSES of them (seeded). Only its variance is used."""
        if self._honest_rows is not None:
            rows, where = np.asarray(self._honest_rows, dtype=int), "validation split (not trained on)"
        else:
            out = set(self.rejected_rows_ or [])
            rows, where = np.array([i for i in range(data.n) if i not in out], dtype=int), "every training pose (a model of few parameters)"
        if len(rows) < UNCERTAINTY_MIN_POSES:
            self.uncertainty_info_ = {"model": None, "reason": f"only {len(rows)} poses the model did not train on (needs {UNCERTAINTY_MIN_POSES})"}
            return
        if len(rows) > UNCERTAINTY_MAX_POSES:
            rows = np.sort(np.random.default_rng(self.seed).choice(rows, size=UNCERTAINTY_MAX_POSES, replace=False))
        part = data.subset(rows)
        P, R = self._predict(part.q, part.target)
        dP, dpsi = self._base_residuals(part, P, R)
        self.uncertainty_ = self._gp_model(UNCERTAINTY_GP).fit(part.q, dP, dpsi if self.orientation_ else None)
        self.uncertainty_info_ = {"model": "residual_gp", "fitted_on": where, "n_poses": int(len(rows)), "mean_applied": False} | self._outside_entry(data.q, part)

    def _outside_entry(self, q_seen: np.ndarray, part: Measurements) -> dict:
        """What :meth:`pose_uncertainty` needs outside the joint region of the fit poses
        ``q_seen``: the region (:class:`JointRegion`) and the 95 % quantiles of the *skeleton's*
        residual norms on the uncertainty model's poses ``part`` (mm, deg). There the model's
        correction over its skeleton was never validated, so its error is bounded only by the
        skeleton's plus the correction itself."""
        Pt, Rt = self._skeleton_base(part.q, part.target)
        dP, dpsi = self._base_residuals(part, Pt, Rt)
        rot = None if dpsi is None or not self.orientation_ else float(np.degrees(np.quantile(np.linalg.norm(dpsi, axis=-1), 0.95)))
        return {"region": JointRegion.of(q_seen).to_dict(), "outside_pos_mm": float(np.quantile(np.linalg.norm(dP, axis=-1), 0.95)), "outside_rot_deg": rot}

    def _outside_radii(self, q: np.ndarray, target, r_pos: np.ndarray, r_rot: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """The radii raised outside the fit poses' joint region: ``max(r, (1 − w)·r_out)``, ``w``
        the region's fade weight (1 inside, 0 at FADE_DEG outside, as the networks fade) and
        ``r_out = skeleton's 95 % residual + ‖model − skeleton‖`` at the pose (the triangle
        inequality on an unvalidated correction). Inside the region the GP's radius stands."""
        info = self.uncertainty_info_ or {}
        if not info.get("region"):
            return r_pos, r_rot
        w = JointRegion.from_dict(info["region"]).weight(torch.as_tensor(q)).numpy()
        out = np.flatnonzero(w < 1.0)
        if not out.size:
            return r_pos, r_rot
        tg = target if target is None or np.ndim(target) == 0 else np.asarray(target, dtype=object)[out]
        Pm, Rm = self._predict(q[out], tg)
        Pt, Rt = self._skeleton_base(q[out], tg)
        r_pos = r_pos.copy()
        r_pos[out] = np.maximum(r_pos[out], (1.0 - w[out]) * (info["outside_pos_mm"] + np.linalg.norm(Pm - Pt, axis=-1)))
        if r_rot is not None and info.get("outside_rot_deg") is not None:
            r_rot = r_rot.copy()
            r_rot[out] = np.maximum(r_rot[out], (1.0 - w[out]) * (info["outside_rot_deg"] + orientation_errors(Rm, Rt)))
        return r_pos, r_rot

    def _check_enough_poses(self, robot: Robot, data: Measurements) -> None:
        """One rule for every method (:func:`check_enough_poses`), on the unknowns the method's
        model has on a well-spread campaign: the count does not shrink with the data (the
        identifiable set of 4 poses is smaller than that of 40), so the advice is one number."""
        kind = {"hybrid": "lm", "coupled": "lm", "gp": "lm"}.get(self.method, self.method) if self.prior == "lm" or self.method in GEOMETRIC_METHODS else self.prior
        if kind in ("nominal", "dnn") or self.method == "dnn" or data.n >= _GENERIC_POSES:
            return
        opts, joint_errors = self._ident_options()
        je = joint_errors if kind == "lm" and joint_errors not in (None, "auto") else "none"
        check_enough_poses(data, _generic_unknowns(robot, kind, data.has_orientation, je, (tuple(data.sessions), tuple(data.targets))), f"the '{self.method}' calibration")

    def _skeleton_only(self, robot: Robot, data: Measurements, n_val: int) -> None:
        """Too few validation poses for any network branch to be kept: no networks, the LM
        skeleton on every pose, with the joint errors asked for, or else those that K-fold
        cross-validation on every pose supports (:meth:`_kfold_joint_errors`)."""
        res = self._kfold_joint_errors(robot, data, n_val) if self._ident_options()[1] in (None, "auto") else None
        self._refit_skeleton(robot, data, res)
        self.train_config_ = self._train_config()
        self.kept_ = {"position": "skeleton", "orientation": "skeleton" if data.has_orientation else None}
        why = f"only {n_val} validation poses (needs {MIN_VALIDATION_POSES}): networks not trained"
        self.validation_ = {"n": int(n_val), "tests": {b: {"test": None, "p_value": None, "n": int(n_val), "kept": False, "reason": why} for b, v in self.kept_.items() if v}}

    def _train_config(self):
        """The training settings of this fit: the preset with the user's parameters and the fit's seed."""
        from armcal.learning.training import resolve_config

        cfg = resolve_config(self.preset, self.params)
        return type(cfg).from_dict({"seed": int(self.seed)}, base=cfg)

    def _fit_networks(self, robot: Robot, data: Measurements) -> None:
        """Skeleton on the training split, then the residual networks on the rows that are not
        outliers, then the keep-the-better test of each branch on the validation split."""
        from armcal.learning.training import ResidualSet, train_residual_networks

        cfg = self.train_config_ = self._train_config()
        rows_train, rows_val = split_rows(data.q, (1.0 - self.val_fraction, self.val_fraction), self.seed)  # = data.split(...)
        train, val = data.subset(rows_train), data.subset(rows_val)
        self.geometric_, self.identification_ = self._skeleton(robot, train, val)
        sets = []
        for part in (train, val):
            P, R = self.geometric_.to_base(part.position, part.rotation, part.session) if self.method != "dnn" else (part.position, part.rotation)
            Pt, Rt = self._skeleton_base(part.q, part.target)
            sets.append(ResidualSet(part.q, Pt, Rt if part.has_orientation else None, P, R))
        lm_out = set(self.identification_.outliers) if self.identification_ is not None else set()
        if self._ident_options()[0].get("outliers") == "keep":  # the user keeps every row: so do the networks
            keep_a, keep_v = np.ones(train.n, dtype=bool), np.ones(val.n, dtype=bool)
        else:
            keep_a, keep_v = _inliers(sets[0], lm_out), _inliers(sets[1], set())
        self.rejected_rows_ = sorted(int(rows_train[i]) for i in np.flatnonzero(~keep_a)) + sorted(int(rows_val[i]) for i in np.flatnonzero(~keep_v))
        tr, va = _subset(sets[0], keep_a), _subset(sets[1], keep_v)
        self._honest_rows = rows_val[keep_v]
        mode = "coupled" if self.method == "coupled" else "decoupled"
        self.networks_, self.history_ = train_residual_networks(tr, va, config=cfg, mode=mode, progress=self.progress)
        self.kept_ = {"position": "network", "orientation": "network" if data.has_orientation else None}
        self.region_ = JointRegion.of(tr.q) if self.method != "dnn" else None
        Ph, Rh = self._predict(va.q, val.target[keep_v] if val.target is not None else None)
        self.validation_ = {"n": len(va.q), "skeleton": error_report(va.P_meas, va.R_meas, va.P_skel, va.R_skel)}
        self.validation_["networks"] = error_report(va.P_meas, va.R_meas, Ph, Rh if va.R_meas is not None else None)
        self.validation_["tests"] = tests = _branch_tests(va, Ph, Rh)
        if self.keep_better and self.method != "dnn":
            for branch, t in tests.items():
                if not t["kept"]:
                    self.kept_[branch] = "skeleton"
            if all(v in ("skeleton", None) for v in self.kept_.values()) and self.prior == "lm":
                self._refit_skeleton(robot, data)

    def _refit_skeleton(self, robot: Robot, data: Measurements, res: IdentificationResult | None = None) -> None:
        """No branch kept: the model is its skeleton, so identify it on every pose (training and
        validation), with the joint-error model chosen on the split, as ``method="lm"`` would
        (``res``: that identification, when the choice already made it)."""
        if res is None:
            opts, joint_errors = self._ident_options()
            chosen = (self.joint_error_choice_ or {}).get("chosen") or (joint_errors if joint_errors not in (None, "auto") else "none")
            res = identify(data, robot, "lm", {**opts, "joint_errors": chosen})
        self.geometric_, self.identification_ = res.model, res
        self.rejected_rows_ = list(res.outliers)
        self._honest_rows = None  # identified on every pose: its few parameters leave the residuals nearly honest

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
        another thread count would switch torch's pool at every call (docs/compensation-notes.md)."""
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

    def _forward(self) -> HybridForward:
        """The forward model of the fitted state, rebuilt when that state was replaced."""
        held = (self.geometric_, self.geometric_.robot, self.geometric_.joints, self.networks_, self.region_, getattr(self, "gp_", None), getattr(self, "stack_", None))
        state = (held, tuple(sorted((self.kept_ or {}).items())), self.method)
        cached = self.__dict__.get("_forward_cache")
        if cached is None or any(a is not b for a, b in zip(cached[0][0], held)) or cached[0][1:] != state[1:]:
            skeleton = self.method != "dnn"
            module = HybridForward(self.geometric_.robot if skeleton else None, self.geometric_.joints, self.networks_, self.kept_, self.region_)
            if self.method == "gp":
                module = _GPForward(module, self.gp_)
            elif getattr(self, "stack_", None) is not None:
                module = _StackForward(module, self.stack_)
            cached = self._forward_cache = (state, module)
        return cached[1]

    def _joints(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        n = self.geometric_.robot.n_joints
        if q.ndim != 2 or q.shape[1] != n:
            raise DataError(f"joint angles: expected shape (N, {n}) in rad, found {q.shape}")
        return q

    def _predict(self, q: np.ndarray, target=None, session=None, tracker: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(P (N, 3) mm, R (N, 3, 3)) of the forward model, in the base frame or (``tracker``) the
        session's; cache-sized chunks are several times faster than one huge batch."""
        n = len(q)
        model = self._forward()
        geo = self.geometric_
        if n <= FEW_POSES and isinstance(model, (HybridForward, _StackForward)):  # a few poses: the NumPy twin of the same pass
            tool = _frames_numpy(geo.tools, target, geo.resolve_targets, n)
            base = _frames_numpy(geo.bases, session, geo.resolve_sessions, n) if tracker else None
            with limit_threads(self.num_threads):
                pose = model.pose_numpy(q, tool, base)
            if pose is not None:  # None: not applicable
                return pose
        tools = geo.tool_matrices(target, n)
        bases = geo.base_matrices(session, n) if tracker else None
        qt = torch.as_tensor(q)
        c = _GP_CHUNK if self.method == "gp" or getattr(self, "stack_", None) is not None else _CHUNK
        P, R = np.empty((n, 3)), np.empty((n, 3, 3))
        with limit_threads(self.num_threads), torch.inference_mode():
            for i in range(0, n, c):
                T = model(qt[i : i + c], tools[i : i + c], None if bases is None else bases[i : i + c]).numpy()
                P[i : i + c], R[i : i + c] = T[:, :3, 3], T[:, :3, :3]
        return P, R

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
        (in-sample, where it means little and the radii cost ~3 ms a pose)."""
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
        with limit_threads(self.num_threads):
            r_pos, r_rot = self.uncertainty_.radius95(q, orientation=orientation)
            if self.method != "gp" and getattr(self, "stack_", None) is None:  # the GP's mean is the model's remaining bias, not applied: the radius must hold it too
                dP, dpsi = self.uncertainty_.predict(q)
                r_pos = r_pos + np.linalg.norm(dP, axis=-1)
                r_rot = None if r_rot is None or dpsi is None else r_rot + np.degrees(np.linalg.norm(dpsi, axis=-1))
        r_pos, r_rot = self._outside_radii(q, target, np.asarray(r_pos, dtype=np.float64), None if r_rot is None else np.asarray(r_rot, dtype=np.float64))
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

    def refit_base(self, data: Measurements) -> "Calibrator":
        """A copy whose base frames are registered on ``data`` (a new tracker placement)."""
        self._fitted()
        new = copy.copy(self)
        res = identify(data, self.geometric_, "base", self._ident_options()[0])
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
        meta = {
            "method": self.method,
            "prior": self.prior if self.method in NETWORK_METHODS and self.method != "dnn" else None,
            "robot_name": self.geometric_.robot.name,
            "convention": self.geometric_.robot.convention,
            "orientation": bool(self.orientation_),
            "seed": int(self.seed),
            "frames": self.geometric_.to_dict(),
            "identification": None if self.identification_ is None else self.identification_.to_dict(),
            "networks": None if self.networks_ is None else {"config": self.networks_.config(), "file": "networks.npz"},
            "kept": self.kept_,
            "joint_region": None if self.region_ is None else self.region_.to_dict(),
            "joint_error_choice": self.joint_error_choice_,
            # the settings asked for, also when too few validation poses left the networks untrained (history None)
            "training": None if self.train_config_ is None else {"config": self.train_config_.to_dict(), "history": self.history_},
            "validation": self.validation_,
            "fit_seconds": self.fit_seconds_,
            "position_only": not self.orientation_,
            "rejected_rows": [int(i) for i in getattr(self, "rejected_rows_", None) or []],
            "provenance": (getattr(self, "provenance_", None) or {}) | (provenance or {}) or None,
            "uncertainty": self._uncertainty_meta(),
        }
        if heldout is not None:
            meta["heldout"] = heldout
        robot = self.geometric_.identified_robot()
        arrays = None if self.networks_ is None else self.networks_.to_arrays()
        gp_arrays = None if getattr(self, "uncertainty_", None) is None else self.uncertainty_.to_arrays()
        return write_model_dir(path, robot, meta, arrays, nominal_robot=self.nominal_robot_, uncertainty_arrays=gp_arrays)

    def _uncertainty_meta(self) -> dict | None:
        """``model.json``'s ``uncertainty`` entry: what the uncertainty model was fitted on and
        its state (:meth:`ResidualGP.to_dict`; arrays in ``uncertainty.npz``), or why there is none."""
        info = dict(getattr(self, "uncertainty_info_", None) or {})
        if getattr(self, "uncertainty_", None) is None:
            return info or None
        if isinstance(self.uncertainty_, ResidualStack):
            return info | {"stack": self.uncertainty_.to_dict(), "file": UNCERTAINTY_FILE}
        return info | {"gp": self.uncertainty_.to_dict(), "file": UNCERTAINTY_FILE}


def _identification_from_dict(d: dict | None, model: GeometricModel) -> IdentificationResult | None:
    """The saved identification report (:meth:`IdentificationResult.to_dict`) as the result it
    was written from, with ``model`` (the loaded skeleton) as its model."""
    if not d:
        return None
    kw = {k: v for k, v in d.items() if k in {f.name for f in fields(IdentificationResult)} - {"model"}}
    kw["status"] = Status(kw["status"])
    kw["parameters"] = [ParameterInfo(**p) for p in kw.get("parameters", [])]
    return IdentificationResult(model=model, **kw)


def _load_uncertainty(cal: Calibrator, path, meta: dict) -> None:
    """Set ``uncertainty_`` / ``uncertainty_info_`` (and the gp method's ``gp_``) from a model
    directory; a directory written before armcal stored an uncertainty model has none."""
    entry = meta.get("uncertainty")
    cal.gp_ = cal.uncertainty_ = cal.stack_ = None
    if entry is None:
        cal.uncertainty_info_ = {"model": None, "reason": "the model directory was written before armcal stored an uncertainty model"}
    else:
        cal.uncertainty_info_ = {k: v for k, v in entry.items() if k not in ("gp", "stack", "file")}
        if entry.get("stack"):
            try:
                cal.uncertainty_ = cal.stack_ = ResidualStack.from_dict(entry["stack"], read_uncertainty_arrays(path))
            except (KeyError, TypeError, ValueError) as exc:
                raise ModelFileError(f"{path}: the residual stack in model.json / {UNCERTAINTY_FILE} is unreadable ({exc}); recalibrate") from None
        elif entry.get("gp"):
            cal.uncertainty_ = ResidualGP.from_dict(entry["gp"], read_uncertainty_arrays(path))
    if cal.method == "gp":
        if cal.uncertainty_ is None:
            raise ModelFileError(f"{path}: a gp model needs its GP (model.json 'uncertainty' and {UNCERTAINTY_FILE}), which is missing; recalibrate")
        cal.gp_ = cal.uncertainty_


def load(path) -> Calibrator:
    """A fitted :class:`Calibrator` from a model directory; ModelFileError if it is unusable."""
    robot, meta, arrays = read_model_dir(path)
    nominal = read_nominal_robot(path)
    if nominal is None and robot.name in builtin_robots():  # written before nominal_robot.toml
        nominal = load_robot(robot.name)
    try:
        cal = Calibrator(nominal or robot, method=meta["method"], prior=meta.get("prior") or "lm", seed=meta.get("seed", 0))
        cal.robot_ = robot
        cal.nominal_robot_ = nominal
        cal.geometric_ = GeometricModel.from_dict(robot, meta["frames"])
        cal.orientation_ = bool(meta["orientation"])
        cal.identification_ = _identification_from_dict(meta.get("identification"), cal.geometric_)
        cal.kept_ = meta.get("kept") or {}
        cal.region_ = JointRegion.from_dict(meta["joint_region"]) if meta.get("joint_region") else None
        cal.joint_error_choice_ = meta.get("joint_error_choice")
        cal.history_ = (meta.get("training") or {}).get("history")
        cal.validation_ = meta.get("validation")
        cal.fit_seconds_ = meta.get("fit_seconds")
        cal.rejected_rows_ = list(meta.get("rejected_rows") or [])
        cal.provenance_ = meta.get("provenance")  # None for a model written before armcal recorded it
        cal.train_config_ = None
        cal.networks_ = None
        _load_uncertainty(cal, path, meta)
        if meta.get("networks"):
            if arrays is None:
                raise ModelFileError(f"{path}: the model needs networks.npz, which is missing; recalibrate")
            from armcal.learning.networks import ResidualNetworks

            cal.networks_ = ResidualNetworks.from_arrays(arrays, meta["networks"]["config"])
    except ModelFileError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(f"{path}: model.json is incomplete or damaged ({exc.__class__.__name__}: {exc}); recalibrate") from None
    return cal
