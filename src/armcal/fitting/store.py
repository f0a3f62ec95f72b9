"""A calibrator's fitted state in a model directory (:mod:`armcal.data.modelstore`'s format):
:func:`write_state` and :func:`read_state`, both through :class:`~armcal.fitting.state.FittedState`.

``model.json`` holds the settings that made the model (method, prior, seed), the skeleton's
frames and identification report, the network configuration, the validation, training and
joint-error records, the provenance and the uncertainty model's state; the arrays go to
``networks.npz`` and ``uncertainty.npz``.
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

from armcal.data.modelstore import UNCERTAINTY_FILE, read_model_dir, read_nominal_robot, read_uncertainty_arrays, write_model_dir
from armcal.errors import ModelFileError
from armcal.fitting.state import FittedState
from armcal.identification.identify import IdentificationResult, ParameterInfo, Status
from armcal.learning.forward import JointRegion
from armcal.learning.gp import ResidualGP
from armcal.learning.networks import ResidualNetworks
from armcal.learning.stack import ResidualStack
from armcal.methods import NETWORK_METHODS
from armcal.model.geometric import GeometricModel
from armcal.model.robot import builtin_robots, load_robot

__all__ = ["read_state", "write_state"]


def _uncertainty_meta(state: FittedState) -> dict | None:
    """``model.json``'s ``uncertainty`` entry: what the uncertainty model was fitted on and
    its state (:meth:`ResidualGP.to_dict`; arrays in ``uncertainty.npz``), or why there is none."""
    info = dict(state.uncertainty_info_ or {})
    if state.uncertainty_ is None:
        return info or None
    if isinstance(state.uncertainty_, ResidualStack):
        return info | {"stack": state.uncertainty_.to_dict(), "file": UNCERTAINTY_FILE}
    return info | {"gp": state.uncertainty_.to_dict(), "file": UNCERTAINTY_FILE}


def write_state(path, state: FittedState, settings: dict, *, heldout: dict | None = None, provenance: dict | None = None) -> Path:
    """Write the model directory of ``state``; ``settings``: the calibrator's ``method``,
    ``prior`` and ``seed``; ``heldout``: optional held-out scores (``model.json``'s ``heldout``);
    ``provenance``: entries added to (or replacing) the fit's ``provenance_``."""
    method = settings["method"]
    meta = {
        "method": method,
        "prior": settings["prior"] if method in NETWORK_METHODS and method != "dnn" else None,
        "robot_name": state.geometric_.robot.name,
        "convention": state.geometric_.robot.convention,
        "orientation": bool(state.orientation_),
        "seed": int(settings["seed"]),
        "frames": state.geometric_.to_dict(),
        "identification": None if state.identification_ is None else state.identification_.to_dict(),
        "networks": None if state.networks_ is None else {"config": state.networks_.config(), "file": "networks.npz"},
        "kept": state.kept_,
        "joint_region": None if state.region_ is None else state.region_.to_dict(),
        "joint_error_choice": state.joint_error_choice_,
        # the settings asked for, also when too few validation poses left the networks untrained (history None)
        "training": None if state.train_config_ is None else {"config": state.train_config_.to_dict(), "history": state.history_},
        "validation": state.validation_,
        "fit_seconds": state.fit_seconds_,
        "position_only": not state.orientation_,
        "rejected_rows": [int(i) for i in state.rejected_rows_ or []],
        "provenance": (state.provenance_ or {}) | (provenance or {}) or None,
        "uncertainty": _uncertainty_meta(state),
    }
    if heldout is not None:
        meta["heldout"] = heldout
    robot = state.geometric_.identified_robot()
    arrays = None if state.networks_ is None else state.networks_.to_arrays()
    gp_arrays = None if state.uncertainty_ is None else state.uncertainty_.to_arrays()
    return write_model_dir(path, robot, meta, arrays, nominal_robot=state.nominal_robot_, uncertainty_arrays=gp_arrays)


def _identification_from_dict(d: dict | None, model: GeometricModel) -> IdentificationResult | None:
    """The saved identification report (:meth:`IdentificationResult.to_dict`) as the result it
    was written from, with ``model`` (the loaded skeleton) as its model."""
    if not d:
        return None
    kw = {k: v for k, v in d.items() if k in {f.name for f in fields(IdentificationResult)} - {"model"}}
    kw["status"] = Status(kw["status"])
    kw["parameters"] = [ParameterInfo(**p) for p in kw.get("parameters", [])]
    return IdentificationResult(model=model, **kw)


def _read_uncertainty(path, meta: dict) -> dict:
    """``uncertainty_`` / ``uncertainty_info_`` / ``stack_`` and the gp method's ``gp_`` from a
    model directory; a directory written before armcal stored an uncertainty model has none."""
    entry = meta.get("uncertainty")
    out = {"gp_": None, "uncertainty_": None, "stack_": None}
    if entry is None:
        out["uncertainty_info_"] = {"model": None, "reason": "the model directory was written before armcal stored an uncertainty model"}
    else:
        out["uncertainty_info_"] = {k: v for k, v in entry.items() if k not in ("gp", "stack", "file")}
        if entry.get("stack"):
            try:
                out["uncertainty_"] = out["stack_"] = ResidualStack.from_dict(entry["stack"], read_uncertainty_arrays(path))
            except (KeyError, TypeError, ValueError) as exc:
                raise ModelFileError(f"{path}: the residual stack in model.json / {UNCERTAINTY_FILE} is unreadable ({exc}); recalibrate") from None
        elif entry.get("gp"):
            out["uncertainty_"] = ResidualGP.from_dict(entry["gp"], read_uncertainty_arrays(path))
    if meta["method"] == "gp":
        if out["uncertainty_"] is None:
            raise ModelFileError(f"{path}: a gp model needs its GP (model.json 'uncertainty' and {UNCERTAINTY_FILE}), which is missing; recalibrate")
        out["gp_"] = out["uncertainty_"]
    return out


def read_state(path) -> tuple[dict, FittedState]:
    """The calibrator settings (``robot``: the nominal robot, else the identified one; ``method``,
    ``prior``, ``seed``) and the fitted state of a model directory; ModelFileError if it is unusable."""
    robot, meta, arrays = read_model_dir(path)
    nominal = read_nominal_robot(path)
    if nominal is None and robot.name in builtin_robots():  # written before nominal_robot.toml
        nominal = load_robot(robot.name)
    try:
        settings = {"robot": nominal or robot, "method": meta["method"], "prior": meta.get("prior") or "lm", "seed": meta.get("seed", 0)}
        geometric = GeometricModel.from_dict(robot, meta["frames"])
        entries = dict(
            robot_=robot,
            nominal_robot_=nominal,
            geometric_=geometric,
            orientation_=bool(meta["orientation"]),
            identification_=_identification_from_dict(meta.get("identification"), geometric),
            kept_=meta.get("kept") or {},
            region_=JointRegion.from_dict(meta["joint_region"]) if meta.get("joint_region") else None,
            joint_error_choice_=meta.get("joint_error_choice"),
            history_=(meta.get("training") or {}).get("history"),
            validation_=meta.get("validation"),
            fit_seconds_=meta.get("fit_seconds"),
            rejected_rows_=list(meta.get("rejected_rows") or []),
            provenance_=meta.get("provenance"),  # None for a model written before armcal recorded it
            train_config_=None,
            networks_=None,
            honest_rows_=None,  # not stored: which rows of the fit data were honest is known in the fit only
        )
        entries |= _read_uncertainty(path, meta)
        if meta.get("networks"):
            if arrays is None:
                raise ModelFileError(f"{path}: the model needs networks.npz, which is missing; recalibrate")
            entries["networks_"] = ResidualNetworks.from_arrays(arrays, meta["networks"]["config"])
    except ModelFileError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(f"{path}: model.json is incomplete or damaged ({exc.__class__.__name__}: {exc}); recalibrate") from None
    return settings, FittedState(**entries)
