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
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from armcal._threads import limit_threads
from armcal.errors import ArmcalError, ModelFileError
from armcal.model.geometric import GeometricModel
from armcal.identification.identify import IdentificationOptions, IdentificationResult, identify
from armcal.data.measurements import Measurements
from armcal.methods import GEOMETRIC_METHODS, METHODS, NETWORK_METHODS, PRIORS
from armcal.geometry.metrics import error_report
from armcal.data.modelstore import read_model_dir, write_model_dir
from armcal.model.robot import Robot, load_robot
from armcal.geometry.rotations import so3_exp, so3_log

__all__ = ["Calibrator", "load", "METHODS", "GEOMETRIC_METHODS", "PRIORS"]

_CHUNK = 16384
FADE_DEG = 10.0  # network corrections fade to zero over this distance outside the trained joint region
AUTO_MAX_CONDITION = 1e3  # a joint-error model must be at least this well conditioned to be chosen
AUTO_MIN_GAIN = 0.05  # … and improve the validation RMSE by this share


class JointRegion:
    """The joint-space region a network was trained on: per joint, the arc of the circle the
    training angles cover (the encoding is 2π-periodic), as centre and half-width (rad)."""

    def __init__(self, center, half_width):
        self.center = np.asarray(center, dtype=np.float64)
        self.half_width = np.asarray(half_width, dtype=np.float64)

    @classmethod
    def of(cls, q: np.ndarray) -> "JointRegion":
        centers, halves = [], []
        for col in np.asarray(q, dtype=np.float64).T:
            a = np.sort(np.mod(col, 2 * np.pi))
            gaps = np.diff(np.concatenate([a, a[:1] + 2 * np.pi]))
            k = int(np.argmax(gaps))
            start, width = a[(k + 1) % len(a)], 2 * np.pi - gaps[k]
            centers.append(start + width / 2)
            halves.append(np.pi if gaps[k] < 2 * np.radians(FADE_DEG) else width / 2)
        return cls(centers, halves)

    def weight(self, q: torch.Tensor) -> torch.Tensor:
        """(N,) 1 inside the region, fading linearly to 0 at FADE_DEG outside it (differentiable)."""
        c = torch.as_tensor(self.center, dtype=q.dtype)
        h = torch.as_tensor(self.half_width, dtype=q.dtype)
        d = torch.remainder(q - c + torch.pi, 2 * torch.pi) - torch.pi  # wrapped to [-π, π)
        outside = torch.relu(d.abs() - h).amax(dim=-1)
        return torch.clamp(1.0 - outside / np.radians(FADE_DEG), 0.0, 1.0)

    def to_dict(self) -> dict:
        return {"center": self.center.tolist(), "half_width": self.half_width.tolist(), "fade_deg": FADE_DEG}

    @classmethod
    def from_dict(cls, d: dict) -> "JointRegion":
        return cls(d["center"], d["half_width"])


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

    Fitted attributes: ``geometric_`` (the skeleton), ``identification_`` (the LM report or None),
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
        dP, dR = self._corrections(qv)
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
        """Network corrections (ΔP mm, ΔR) of the kept branches, faded outside the trained region."""
        if self.networks_ is None:
            return None, None
        with torch.inference_mode():
            dP, dR = self.networks_.predict(q)
        if self.region_ is not None:
            w = self.region_.weight(torch.as_tensor(np.asarray(q, dtype=np.float64)))
            if bool((w < 1).any()):
                dP = dP * w.numpy()[:, None]
                dR = so3_exp(so3_log(torch.as_tensor(dR)) * w[:, None]).numpy()
        if self.kept_.get("position") != "network":
            dP = None
        if self.kept_.get("orientation") != "network":
            dR = None
        return dP, dR

    def predict_base(self, q, target=None) -> tuple[np.ndarray, np.ndarray]:
        """Predicted target pose in the robot base frame: (P (N, 3) mm, R (N, 3, 3))."""
        self._fitted()
        with limit_threads(self.num_threads):
            return self._predict_base(np.asarray(q, dtype=np.float64), target)

    def _predict_base(self, q, target=None) -> tuple[np.ndarray, np.ndarray]:
        if len(q) > _CHUNK:  # cache-sized chunks: several times faster than one huge batch
            labels = self.geometric_.resolve_targets(target, len(q)) if self.method != "dnn" else None
            parts = [self._predict_base(q[i : i + _CHUNK], None if labels is None else labels[i : i + _CHUNK]) for i in range(0, len(q), _CHUNK)]
            return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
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
            w = self.region_.weight(q) if self.region_ is not None else torch.ones(n, dtype=torch.float64)
            if self.kept_.get("position") == "network":
                P = Pt + self.networks_.position_from_features(x) * w[:, None]
            if self.kept_.get("orientation") == "network":
                dR = self.networks_.orientation_from_features(x)
                if self.region_ is not None:
                    dR = so3_exp(so3_log(dR) * w[:, None])
                R = dR @ Rt
        from armcal.geometry.rotations import make_pose

        return make_pose(R, P)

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
