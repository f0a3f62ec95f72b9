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

The networks correct the pose in the robot base frame: ``P = P_t + ΔP``, ``R = ΔR·R_t``; the session's
base frame maps the result into the tracker frame. On validation data each branch is kept only if it
beats the skeleton alone (``kept_`` says which), so the networks never make a model worse than its
skeleton on the validation split.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import torch

from armcal._threads import limit_threads
from armcal.errors import ArmcalError, DataError, ModelFileError
from armcal.model.geometric import GeometricModel
from armcal.identification.identify import IdentificationOptions, IdentificationResult, ParameterInfo, Status, identify
from armcal.data.measurements import Measurements
from armcal.methods import GEOMETRIC_METHODS, METHODS, NETWORK_METHODS, PRIORS
from armcal.geometry.metrics import error_report
from armcal.data.modelstore import read_model_dir, read_nominal_robot, write_model_dir
from armcal.model.robot import Robot, builtin_robots, load_robot
from armcal.learning.forward import HybridForward, JointRegion

__all__ = ["Calibrator", "load", "METHODS", "GEOMETRIC_METHODS", "PRIORS"]

_CHUNK = 16384
AUTO_MAX_CONDITION = 1e3  # a joint-error model must be at least this well conditioned to be chosen
AUTO_MIN_GAIN = 0.05  # … and improve the validation RMSE by this share


def _position_rmse(model: GeometricModel, meas: Measurements) -> float:
    """Position RMSE (mm) of a geometric model on a campaign."""
    P, _ = model.pose(meas.q, meas.session, meas.target)
    return float(np.sqrt(np.mean(np.sum((P - meas.position) ** 2, axis=-1))))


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

    Fitted attributes (the same after :func:`load`): ``geometric_`` (the skeleton),
    ``identification_`` (the :class:`IdentificationResult` or None; after a load its ``model`` is
    the loaded skeleton), ``nominal_robot_`` (the robot file the calibration started from; None
    only for a model directory written before armcal saved it and of no built-in robot),
    ``networks_`` (None for geometric methods), ``kept_``, ``history_``, ``validation_``,
    ``fit_seconds_``.
    """

    def __init__(self, robot, *, method="hybrid", prior="lm", preset=None, params=None, identification=None, val_fraction=0.15, seed=0, keep_better=True, progress=None, num_threads=1):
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
        if self.method in GEOMETRIC_METHODS:
            if joint_errors == "auto":
                raise ArmcalError("joint_errors 'auto' chooses on a validation split: use it with --method hybrid, or give none, harmonics, gravity or all")
            res = identify(meas, robot, self.method, opts if joint_errors is None else {**opts, "joint_errors": joint_errors})
            return res.model, res
        if self.prior == "nominal":
            return GeometricModel.nominal(robot, meas.sessions, meas.targets), None
        if self.prior == "frames":
            res = identify(meas, robot, "frames", opts)
            return res.model, res
        if joint_errors not in (None, "auto"):
            res = identify(meas, robot, "lm", {**opts, "joint_errors": joint_errors})
            return res.model, res
        return self._auto_joint_errors(robot, meas, val, opts)

    def _auto_joint_errors(self, robot, train, val, opts) -> tuple[GeometricModel, IdentificationResult]:
        """The LM skeleton with the joint-error model that the validation split supports.

        A joint-error model is taken only if it is well conditioned (condition number below
        AUTO_MAX_CONDITION: harmonics fitted on a small arc of a joint extrapolate badly) and
        lowers the validation position RMSE by at least AUTO_MIN_GAIN; else the plain DH model.
        """
        fits = {}
        for kind in ("none", "all", "gravity"):
            if kind == "gravity" and fits.get("all", (None, None, 0))[2] <= AUTO_MAX_CONDITION:
                break
            res = identify(train, robot, "lm", {**opts, "joint_errors": kind})
            rmse = _position_rmse(res.model, val)
            fits[kind] = (res, rmse, res.condition_number)
        best = "none"
        for kind in ("all", "gravity"):
            if kind in fits and fits[kind][2] <= AUTO_MAX_CONDITION and fits[kind][1] < (1.0 - AUTO_MIN_GAIN) * fits[best][1]:
                best = kind
        self.joint_error_choice_ = {k: {"validation_rmse_mm": v[1], "condition_number": v[2]} for k, v in fits.items()} | {"chosen": best}
        return fits[best][0].model, fits[best][0]

    def _skeleton_base(self, q, target) -> tuple[np.ndarray, np.ndarray]:
        n = len(q)
        if self.method == "dnn":
            return np.zeros((n, 3)), np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        with torch.inference_mode():
            T = self.geometric_.base_target(q, target).numpy()
        return T[:, :3, 3], T[:, :3, :3]

    def fit(self, data: Measurements) -> "Calibrator":
        """Fit the model to ``data`` (tracker frame); returns ``self``."""
        self._check()
        t0 = time.perf_counter()
        robot = load_robot(self.robot)
        self.robot_ = robot
        self.nominal_robot_ = robot
        self.orientation_ = data.has_orientation
        self.networks_ = None
        self.region_ = None
        self.joint_error_choice_ = None
        self.history_ = None
        self.kept_ = {}
        self.validation_ = None
        self.train_config_ = None
        if self.method in GEOMETRIC_METHODS:
            self.geometric_, self.identification_ = self._skeleton(robot, data)
            self.fit_seconds_ = time.perf_counter() - t0
            return self
        from armcal.learning.training import fit_residuals, resolve_config

        cfg = resolve_config(self.preset, self.params)
        cfg = type(cfg).from_dict({"seed": int(self.seed)}, base=cfg)
        self.train_config_ = cfg
        train, val = data.split((1.0 - self.val_fraction, self.val_fraction), seed=self.seed)
        self.joint_error_choice_ = None
        self.geometric_, self.identification_ = self._skeleton(robot, train, val)
        parts = []
        for part in (train, val):
            P, R = self.geometric_.to_base(part.position, part.rotation, part.session) if self.method != "dnn" else (part.position, part.rotation)
            Pt, Rt = self._skeleton_base(part.q, part.target)
            parts.append((part.q, Pt, Rt if part.has_orientation else None, P, R))
        (qa, Pta, Rta, Pa, Ra), (qv, Ptv, Rtv, Pv, Rv) = parts
        mode = "coupled" if self.method == "coupled" else "decoupled"
        self.networks_, self.history_ = fit_residuals(qa, Pta, Rta, Pa, Ra, qv, Ptv, Rtv, Pv, Rv, config=cfg, mode=mode, progress=self.progress)
        self.kept_ = {"position": "network", "orientation": "network" if data.has_orientation else None}
        self.region_ = JointRegion.of(qa) if self.method != "dnn" else None
        skeleton_rep = error_report(Pv, Rv, Ptv, Rtv)
        Ph, Rh = self._predict(qv, val.target)
        hybrid_rep = error_report(Pv, Rv, Ph, Rh if Rv is not None else None)
        self.validation_ = {"n": len(qv), "skeleton": skeleton_rep, "networks": hybrid_rep}
        if self.keep_better and self.method != "dnn":
            if hybrid_rep["position_mm"]["rmse"] >= skeleton_rep["position_mm"]["rmse"]:
                self.kept_["position"] = "skeleton"
            if Rv is not None and hybrid_rep["orientation_deg"]["rmse"] >= skeleton_rep["orientation_deg"]["rmse"]:
                self.kept_["orientation"] = "skeleton"
        self.fit_seconds_ = time.perf_counter() - t0
        return self

    # ------------------------------------------------------------------------------------------
    def _fitted(self):
        if not hasattr(self, "geometric_"):
            raise ArmcalError("this Calibrator is not fitted yet: call fit(data) or load(MODEL_DIR)")

    def _forward(self) -> HybridForward:
        """The forward model of the fitted state, rebuilt when that state was replaced."""
        held = (self.geometric_, self.geometric_.robot, self.geometric_.joints, self.networks_, self.region_)
        state = (held, tuple(sorted((self.kept_ or {}).items())), self.method)
        cached = self.__dict__.get("_forward_cache")
        if cached is None or any(a is not b for a, b in zip(cached[0][0], held)) or cached[0][1:] != state[1:]:
            skeleton = self.method != "dnn"
            module = HybridForward(self.geometric_.robot if skeleton else None, self.geometric_.joints, self.networks_, self.kept_, self.region_)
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
        tools = self.geometric_.tool_matrices(target, n)
        bases = self.geometric_.base_matrices(session, n) if tracker else None
        qt = torch.as_tensor(q)
        with limit_threads(self.num_threads), torch.inference_mode():
            parts = [model(qt[i : i + _CHUNK], tools[i : i + _CHUNK], None if bases is None else bases[i : i + _CHUNK]) for i in range(0, n, _CHUNK)]
        T = (parts[0] if len(parts) == 1 else torch.cat(parts)).numpy()
        return np.ascontiguousarray(T[:, :3, 3]), np.ascontiguousarray(T[:, :3, :3])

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

    def score(self, data: Measurements) -> dict:
        """The paper's metrics (eq. 8, 9) on ``data``: ``{"n", "position_mm", "orientation_deg"}``."""
        P, R = self.predict(data.q, data.session, data.target)
        return error_report(data.position, data.rotation, P, R if data.has_orientation else None)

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
    def save(self, path, *, heldout: dict | None = None) -> Path:
        """Write the model directory (see :mod:`armcal.modelstore`); ``heldout``: optional
        held-out scores stored as ``model.json``'s ``heldout`` entry."""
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
            "training": None if self.history_ is None else {"config": self.train_config_.to_dict(), "history": self.history_},
            "validation": self.validation_,
            "fit_seconds": self.fit_seconds_,
        }
        if heldout is not None:
            meta["heldout"] = heldout
        robot = self.geometric_.identified_robot()
        arrays = None if self.networks_ is None else self.networks_.to_arrays()
        return write_model_dir(path, robot, meta, arrays, nominal_robot=self.nominal_robot_)


def _identification_from_dict(d: dict | None, model: GeometricModel) -> IdentificationResult | None:
    """The saved identification report (:meth:`IdentificationResult.to_dict`) as the result it
    was written from, with ``model`` (the loaded skeleton) as its model."""
    if not d:
        return None
    kw = {k: v for k, v in d.items() if k in {f.name for f in fields(IdentificationResult)} - {"model"}}
    kw["status"] = Status(kw["status"])
    kw["parameters"] = [ParameterInfo(**p) for p in kw.get("parameters", [])]
    return IdentificationResult(model=model, **kw)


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
        cal.train_config_ = None
        cal.networks_ = None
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
