"""The MODEL_DIR format: everything ``evaluate``, ``predict`` and ``compensate`` need, in safe files.

A model directory holds:

* ``robot.toml`` — the identified kinematics in the robot-file schema and the input's convention
  (its ``[base]``/``[tool]`` are the first session's and target's frames);
* ``nominal_robot.toml`` — the robot file the calibration started from (the controller's nominal
  robot; absent in directories written before armcal saved it);
* ``model.json`` — format name and version, armcal version, method, all base and tool frames
  (4×4, mm), the identification report (parameters with standard deviations, what was fixed and
  why, condition number), orientation weight, training configuration and history, network
  architecture and scalers' shapes, which branches were kept, and SHA-256 sums of the other files;
* ``networks.npz`` — the residual networks' weights and scalers (hybrid / coupled / dnn only),
  plain arrays loaded with ``allow_pickle=False``;
* ``uncertainty.npz`` — the arrays of the Gaussian-process uncertainty model (the ``gp`` method's
  GP, or the uncertainty model of another method; its settings and hyper-parameters are
  ``model.json``'s ``uncertainty`` entry); absent in directories written before armcal stored
  one, and for models calibrated without it.

Nothing is pickled. A model written by another format version, or by another major.minor
armcal release, or whose files fail their checksums, is refused with one clear line.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from armcal._version import __version__
from armcal._io import atomic_dir
from armcal.errors import ModelFileError, RobotFileError
from armcal.model.robot import parse_robot, robot_to_toml

__all__ = ["FORMAT", "FORMAT_VERSION", "UNCERTAINTY_FILE", "write_model_dir", "read_model_dir", "read_uncertainty_arrays", "read_nominal_robot", "file_sha256", "robot_sha256", "data_overlap_note", "rejected_rows_items", "rejected_file_rows", "rows_text"]

FORMAT = "armcal-model"
FORMAT_VERSION = 1
NOMINAL_ROBOT = "nominal_robot.toml"
UNCERTAINTY_FILE = "uncertainty.npz"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def file_sha256(path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    return _sha256(Path(path))


def robot_sha256(spec) -> str | None:
    """SHA-256 of the robot a calibration started from: the robot file's bytes, a model
    directory's ``robot.toml``, or a built-in robot's TOML text; None for an in-memory robot."""
    from importlib import resources

    if isinstance(spec, (str, Path)):
        f = Path(spec)
        if f.is_dir() and (f / "robot.toml").is_file():
            return _sha256(f / "robot.toml")
        if f.is_file():
            return _sha256(f)
        builtin = resources.files("armcal.model").joinpath("robots", f"{spec}.toml")
        if builtin.is_file():
            return hashlib.sha256(builtin.read_bytes()).hexdigest()
    return None


def data_overlap_note(provenance: dict | None, data_sha256: str | None, n_scored: int, n_training: int | None) -> str | None:
    """A one-line note when scored data are (or overlap) a model's training data, else None.

    Args:
        provenance: the model's ``provenance`` entry (None for a model written before it).
        data_sha256: SHA-256 of the scored file (None if unknown).
        n_scored: poses scored; n_training: how many of them are training poses (None: unknown).
    """
    same_file = bool(provenance and data_sha256 and provenance.get("data_sha256") == data_sha256)
    if same_file or (n_training is not None and n_training == n_scored and n_scored > 0):
        return "note: these data are the training data (in-sample): not a measure of accuracy"
    if n_training:
        return f"note: {n_training} of {n_scored} poses are training poses (in-sample): the figures flatter the model"
    return None


def rejected_file_rows(meta: dict) -> list[int] | None:
    """The calibration data file's own rows (1-based data rows, sorted) rejected as outliers (by
    the LM, or beyond 8 robust sigmas of the skeleton residual in the network stage), or None for
    a model written before armcal recorded them. A model written before the file rows were
    recorded gives its fit-data rows + 1 (the file's rows unless ``--skip-missing`` left some out)."""
    rows = (meta.get("provenance") or {}).get("rejected_file_rows")
    if rows is not None:
        return [int(r) for r in rows]
    rows = meta.get("rejected_rows")
    return None if rows is None else sorted(int(i) + 1 for i in rows)


def rows_text(rows, limit: int = 20) -> str:
    """``2, 3, 4, 15 …`` : the first ``limit`` rows of ``rows``."""
    return ", ".join(str(int(r)) for r in rows[:limit]) + (" …" if len(rows) > limit else "")


def rejected_rows_items(meta: dict) -> list[tuple[str, str]]:
    """(label, value) rows for a report: the calibration data file's rows rejected as outliers
    (:func:`rejected_file_rows`); none for a model written before armcal recorded them."""
    rows = rejected_file_rows(meta)
    if rows is None:
        return []
    return [("rejected outlier rows (data file rows)", f"{len(rows)}" + (f": {rows_text(rows, 50)}" if rows else ""))]


def _major_minor(v: str) -> tuple:
    parts = str(v).split(".")
    return tuple(parts[:2])


def write_model_dir(path, robot, meta: dict, arrays: dict[str, np.ndarray] | None = None, nominal_robot=None, uncertainty_arrays: dict[str, np.ndarray] | None = None) -> Path:
    """Write a model directory atomically (an existing one is replaced only on success);
    ``arrays`` go in ``networks.npz``, ``uncertainty_arrays`` in ``uncertainty.npz``."""
    path = Path(path)
    with atomic_dir(path) as tmp:
        (tmp / "robot.toml").write_text(robot_to_toml(robot, header=f"identified by armcal {__version__} ({meta.get('method')}); lengths mm, angles deg"))
        files = {"robot.toml": _sha256(tmp / "robot.toml")}
        if nominal_robot is not None:
            (tmp / NOMINAL_ROBOT).write_text(robot_to_toml(nominal_robot, header="the nominal robot this model was calibrated from; lengths mm, angles deg"))
            files[NOMINAL_ROBOT] = _sha256(tmp / NOMINAL_ROBOT)
        if arrays is not None:
            np.savez(tmp / "networks.npz", **{k: np.asarray(v) for k, v in arrays.items()})
            files["networks.npz"] = _sha256(tmp / "networks.npz")
        if uncertainty_arrays is not None:
            np.savez(tmp / UNCERTAINTY_FILE, **{k: np.asarray(v) for k, v in uncertainty_arrays.items()})
            files[UNCERTAINTY_FILE] = _sha256(tmp / UNCERTAINTY_FILE)
        doc = {"format": FORMAT, "format_version": FORMAT_VERSION, "armcal_version": __version__, "files": files, **meta}
        (tmp / "model.json").write_text(json.dumps(doc, indent=1, allow_nan=True))
    return path


def read_model_dir(path) -> tuple:
    """(robot, meta, arrays or None) of a model directory; ModelFileError if unusable."""
    path = Path(path)
    if not path.is_dir():
        raise ModelFileError(f"{path}: no model directory here; write one with 'armcal calibrate DATA --out {path}'")
    mj = path / "model.json"
    if not mj.is_file():
        raise ModelFileError(f"{path}: model.json is missing; this is not an armcal model directory (recalibrate)")
    try:
        meta = json.loads(mj.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{mj}: damaged model file ({exc.__class__.__name__}: {exc}); recalibrate to rewrite it") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ModelFileError(f"{mj}: not an armcal model file (format {meta.get('format') if isinstance(meta, dict) else '?'}); recalibrate")
    fv, av = meta.get("format_version"), str(meta.get("armcal_version"))
    if fv != FORMAT_VERSION or _major_minor(av) != _major_minor(__version__):
        raise ModelFileError(
            f"{path}: written by armcal {av} (model format {fv}); this is armcal {__version__} (format {FORMAT_VERSION}): "
            f"recalibrate with this version, or load it with armcal {av}"
        )
    files = meta.get("files", {})
    for name, digest in files.items():
        f = path / name
        if not f.is_file():
            raise ModelFileError(f"{path}: {name} is missing from the model directory; recalibrate")
        if _sha256(f) != digest:
            raise ModelFileError(f"{path}: {name} is damaged or was edited (checksum mismatch); recalibrate, or restore the file")
    try:
        robot = parse_robot((path / "robot.toml").read_text(), str(path / "robot.toml"))
    except RobotFileError as exc:
        raise ModelFileError(str(exc)) from None
    arrays = None
    if "networks.npz" in files:
        try:
            with np.load(path / "networks.npz", allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as exc:  # zipfile / ValueError variants
            raise ModelFileError(f"{path}/networks.npz: damaged weights file ({exc}); recalibrate") from None
    return robot, meta, arrays


def read_uncertainty_arrays(path) -> dict[str, np.ndarray]:
    """The arrays of a model directory's uncertainty model (``uncertainty.npz``, already checked
    by :func:`read_model_dir`); ModelFileError if it is missing or unreadable."""
    f = Path(path) / UNCERTAINTY_FILE
    if not f.is_file():
        raise ModelFileError(f"{path}: {UNCERTAINTY_FILE} is missing from the model directory; recalibrate")
    try:
        with np.load(f, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as exc:  # zipfile / ValueError variants
        raise ModelFileError(f"{f}: damaged uncertainty file ({exc}); recalibrate") from None


def read_nominal_robot(path):
    """The nominal robot saved in a model directory (already checked by :func:`read_model_dir`),
    or None for a directory written before armcal saved it; ModelFileError if it is unreadable."""
    f = Path(path) / NOMINAL_ROBOT
    if not f.is_file():
        return None
    try:
        return parse_robot(f.read_text(), str(f))
    except RobotFileError as exc:
        raise ModelFileError(str(exc)) from None
