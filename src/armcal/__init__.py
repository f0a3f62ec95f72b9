"""armcal: absolute-accuracy calibration of six-axis robot arms.

Units at every interface: lengths in mm, angles in degrees in files and on the command line,
radians in the Python API; quaternions ordered w, x, y, z.

The public API::

    from armcal import Calibrator, load, load_robot, read_measurements
    meas = read_measurements("campaign.csv")             # q1..q6 deg, x y z mm, qw qx qy qz
    cal = Calibrator("staubli_tx2_90l", method="hybrid").fit(meas)
    cal.score(meas); cal.save("model"); cal = load("model")
    P, R = cal.predict(q_rad)                            # tracker frame, mm
"""

from armcal._version import __version__

_API = {
    "Calibrator": "calibrator",
    "load": "calibrator",
    "METHODS": "methods",
    "read_measurements": "data.tables",
    "write_measurements": "data.tables",
    "Measurements": "data.measurements",
    "Robot": "model.robot",
    "load_robot": "model.robot",
    "builtin_robots": "model.robot",
    "GeometricModel": "model.geometric",
    "identify": "identification.identify",
    "IdentificationOptions": "identification.identify",
    "IdentificationResult": "identification.identify",
    "error_report": "geometry.metrics",
    "ArmcalError": "errors",
    "DataError": "errors",
    "RobotFileError": "errors",
    "ModelFileError": "errors",
}

__all__ = ["__version__", *_API]


def __getattr__(name):
    """Import the public API on first use, so that ``armcal --help`` does not wait for torch."""
    if name in _API:
        import importlib

        value = getattr(importlib.import_module(f".{_API[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'armcal' has no attribute {name!r}")
