"""What a model was fitted on (``provenance_``): :func:`make_provenance` and the training-pose
fingerprints (:func:`pose_fingerprints`) that tell later whether scored poses were seen in training."""

from __future__ import annotations

import datetime
import hashlib

import numpy as np

from armcal._version import __version__
from armcal.data.measurements import Measurements
from armcal.model.robot import Robot, robot_to_toml

__all__ = ["make_provenance", "pose_fingerprints"]


def pose_fingerprints(q: np.ndarray) -> list[str]:
    """One 16-hex-digit hash per joint vector (rad, rounded to 1e-6 rad): a compact record of the
    training poses, to tell later whether scored poses were seen in training."""
    q = np.round(np.asarray(q, dtype=np.float64), 6) + 0.0  # + 0.0: -0.0 and 0.0 hash alike
    return [hashlib.blake2b(row.tobytes(), digest_size=8).hexdigest() for row in np.ascontiguousarray(q)]


def make_provenance(data: Measurements, robot: Robot, source: dict | None = None) -> dict:
    """What a model was fitted on: the caller's ``source`` entries (data file, its SHA-256, the
    command line, the robot file's SHA-256) and the pose count, UTC date, armcal version, the
    hash of the robot as TOML text (unless given: :meth:`~armcal.calibrator.Calibrator.fit` gives the robot file's or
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

