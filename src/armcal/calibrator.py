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

import time
from pathlib import Path

import numpy as np
import torch

from .errors import ArmcalError, ModelFileError
from .geometric import GeometricModel
from .identification import IdentificationOptions, IdentificationResult, identify
from .measurements import Measurements
from .metrics import error_report
from .modelstore import read_model_dir, write_model_dir
from .robot import Robot, load_robot

__all__ = ["Calibrator", "load", "METHODS", "GEOMETRIC_METHODS", "PRIORS"]

GEOMETRIC_METHODS = ("nominal", "frames", "lm")
NETWORK_METHODS = ("hybrid", "coupled", "dnn")
METHODS = GEOMETRIC_METHODS + NETWORK_METHODS
PRIORS = ("lm", "frames", "nominal")


def _to_base(geo: GeometricModel, meas: Measurements) -> tuple[np.ndarray, np.ndarray | None]:
    """Measured poses mapped from the tracker frame into the robot base frame of their session."""
    B = geo.base_matrices(meas.session, meas.n).numpy()
    Rb = B[:, :3, :3].transpose(0, 2, 1)
    P = np.einsum("nij,nj->ni", Rb, meas.position - B[:, :3, 3])
    R = None if meas.rotation is None else Rb @ meas.rotation
    return P, R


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

    Fitted attributes: ``geometric_`` (the skeleton), ``identification_`` (the LM report or None),
    ``networks_`` (None for geometric methods), ``kept_``, ``history_``, ``validation_``,
    ``fit_seconds_``.
    """

    def __init__(self, robot, *, method="hybrid", prior="lm", preset=None, params=None, identification=None, val_fraction=0.15, seed=0, keep_better=True, progress=None):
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

    # ------------------------------------------------------------------------------------------
    def _check(self):
        if self.method not in METHODS:
            raise ArmcalError(f"unknown method {self.method!r}: expected one of {', '.join(METHODS)}")
        if self.prior not in PRIORS:
            raise ArmcalError(f"unknown prior {self.prior!r}: expected one of {', '.join(PRIORS)}")
        if not (0.0 < float(self.val_fraction) < 0.5):
            raise ArmcalError(f"val_fraction must be in (0, 0.5), found {self.val_fraction}")

    def _skeleton(self, robot: Robot, meas: Measurements) -> tuple[GeometricModel, IdentificationResult | None]:
        if self.method == "dnn":
            eye = np.eye(4)
            return GeometricModel(robot, {s: eye.copy() for s in meas.sessions[:1]}, {t: eye.copy() for t in meas.targets[:1]}), None
        if self.method in GEOMETRIC_METHODS:
            res = identify(meas, robot, self.method, self.identification)
            return res.model, res
        if self.prior == "nominal":
            return GeometricModel.nominal(robot, meas.sessions, meas.targets), None
        res = identify(meas, robot, self.prior, self.identification)
        return res.model, res

    def _skeleton_base(self, q, target) -> tuple[np.ndarray, np.ndarray]:
        n = len(q)
        if self.method == "dnn":
            return np.zeros((n, 3)), np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        T = self.geometric_.base_target(q, target).numpy()
        return T[:, :3, 3], T[:, :3, :3]

    def fit(self, data: Measurements) -> "Calibrator":
        """Fit the model to ``data`` (tracker frame); returns ``self``."""
        self._check()
        t0 = time.perf_counter()
        robot = load_robot(self.robot)
        self.robot_ = robot
        self.orientation_ = data.has_orientation
        self.networks_ = None
        self.history_ = None
        self.kept_ = {}
        self.validation_ = None
        self.train_config_ = None
        if self.method in GEOMETRIC_METHODS:
            self.geometric_, self.identification_ = self._skeleton(robot, data)
            self.fit_seconds_ = time.perf_counter() - t0
            return self
        from .training import fit_residuals, resolve_config

        cfg = resolve_config(self.preset, self.params)
        cfg = type(cfg).from_dict({"seed": int(self.seed)}, base=cfg)
        self.train_config_ = cfg
        train, val = data.split((1.0 - self.val_fraction, self.val_fraction), seed=self.seed)
        self.geometric_, self.identification_ = self._skeleton(robot, train)
        parts = []
        for part in (train, val):
            P, R = _to_base(self.geometric_, part) if self.method != "dnn" else (part.position, part.rotation)
            Pt, Rt = self._skeleton_base(part.q, part.target)
            parts.append((part.q, Pt, Rt if part.has_orientation else None, P, R))
        (qa, Pta, Rta, Pa, Ra), (qv, Ptv, Rtv, Pv, Rv) = parts
        mode = "coupled" if self.method == "coupled" else "decoupled"
        self.networks_, self.history_ = fit_residuals(qa, Pta, Rta, Pa, Ra, qv, Ptv, Rtv, Pv, Rv, config=cfg, mode=mode, progress=self.progress)
        self.kept_ = {"position": "network", "orientation": "network" if data.has_orientation else None}
        skeleton_rep = error_report(Pv, Rv, Ptv, Rtv)
        dP, dR = self.networks_.predict(qv)
        hybrid_rep = error_report(Pv, Rv, Ptv + dP, (dR @ Rtv) if Rv is not None else None)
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

    def _corrections(self, q) -> tuple[np.ndarray | None, np.ndarray | None]:
        if self.networks_ is None:
            return None, None
        dP, dR = self.networks_.predict(q)
        if self.kept_.get("position") != "network":
            dP = None
        if self.kept_.get("orientation") != "network":
            dR = None
        return dP, dR

    def predict_base(self, q, target=None) -> tuple[np.ndarray, np.ndarray]:
        """Predicted target pose in the robot base frame: (P (N, 3) mm, R (N, 3, 3))."""
        self._fitted()
        q = np.asarray(q, dtype=np.float64)
        Pt, Rt = self._skeleton_base(q, target)
        dP, dR = self._corrections(q)
        P = Pt if dP is None else Pt + dP
        R = Rt if dR is None else dR @ Rt
        return P, R

    def predict(self, q, session=None, target=None) -> tuple[np.ndarray, np.ndarray]:
        """Predicted target pose in the measurement frame: (P (N, 3) mm, R (N, 3, 3)) for q (N, 6) rad."""
        Pb, Rb = self.predict_base(q, target)
        B = self.geometric_.base_matrices(session, len(Pb)).numpy()
        return np.einsum("nij,nj->ni", B[:, :3, :3], Pb) + B[:, :3, 3], B[:, :3, :3] @ Rb

    def forward_base(self, q: torch.Tensor, target=None) -> torch.Tensor:
        """Differentiable (N, 4, 4) ``T_base_target`` (mm) for joint angles q (N, 6) rad (float64 tensor)."""
        self._fitted()
        n = q.shape[0]
        if self.method == "dnn":
            Pt = torch.zeros(n, 3, dtype=torch.float64)
            Rt = torch.eye(3, dtype=torch.float64).expand(n, 3, 3)
        else:
            T = self.geometric_.base_target(q, target)
            Pt, Rt = T[:, :3, 3], T[:, :3, :3]
        P, R = Pt, Rt
        if self.networks_ is not None:
            x = self.networks_.features(q)
            if self.kept_.get("position") == "network":
                P = Pt + self.networks_.position_from_features(x)
            if self.kept_.get("orientation") == "network":
                R = self.networks_.orientation_from_features(x) @ Rt
        from .rotations import make_pose

        return make_pose(R, P)

    def score(self, data: Measurements) -> dict:
        """The paper's metrics (eq. 8, 9) on ``data``: ``{"n", "position_mm", "orientation_deg"}``."""
        P, R = self.predict(data.q, data.session, data.target)
        return error_report(data.position, data.rotation, P, R if data.has_orientation else None)

    def refit_base(self, data: Measurements) -> "Calibrator":
        """A copy whose base frames are registered on ``data`` (a new tracker placement)."""
        self._fitted()
        import copy

        new = copy.copy(self)
        res = identify(data, self.geometric_, "base", self.identification)
        new.geometric_ = self.geometric_.copy()
        new.geometric_.bases = res.model.bases
        return new

    # ------------------------------------------------------------------------------------------
    def save(self, path) -> Path:
        """Write the model directory (see :mod:`armcal.modelstore`)."""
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
            "training": None if self.history_ is None else {"config": self.train_config_.to_dict(), "history": self.history_},
            "validation": self.validation_,
            "fit_seconds": self.fit_seconds_,
        }
        robot = self.geometric_.identified_robot()
        arrays = None if self.networks_ is None else self.networks_.to_arrays()
        return write_model_dir(path, robot, meta, arrays)


def load(path) -> Calibrator:
    """A fitted :class:`Calibrator` from a model directory; ModelFileError if it is unusable."""
    robot, meta, arrays = read_model_dir(path)
    try:
        cal = Calibrator(robot, method=meta["method"], prior=meta.get("prior") or "lm", seed=meta.get("seed", 0))
        cal.robot_ = robot
        cal.geometric_ = GeometricModel.from_dict(robot, meta["frames"])
        cal.orientation_ = bool(meta["orientation"])
        cal.identification_ = None
        cal.identification_report_ = meta.get("identification")
        cal.kept_ = meta.get("kept") or {}
        cal.history_ = (meta.get("training") or {}).get("history")
        cal.validation_ = meta.get("validation")
        cal.fit_seconds_ = meta.get("fit_seconds")
        cal.train_config_ = None
        cal.networks_ = None
        if meta.get("networks"):
            if arrays is None:
                raise ModelFileError(f"{path}: the model needs networks.npz, which is missing; recalibrate")
            from .networks import ResidualNetworks

            cal.networks_ = ResidualNetworks.from_arrays(arrays, meta["networks"]["config"])
    except ModelFileError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(f"{path}: model.json is incomplete or damaged ({exc.__class__.__name__}: {exc}); recalibrate") from None
    return cal
