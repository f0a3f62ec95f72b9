"""Measurement campaigns in and out.

``measurements`` (the :class:`Measurements` container), ``layout`` (file layouts), ``tables``
(readers and writers of measurement, joint and pose tables), ``targets`` (desired poses),
``checks`` (pre-fit checks, :class:`DataWarning`), ``splits`` (train / validation / test
splits of a campaign) and ``modelstore`` (the model directory).

The public names are imported on first use, so that ``import armcal.data.measurements`` does
not load pandas.
"""

_API = {
    "Measurements": "measurements",
    "DEFAULT_SESSION": "measurements",
    "DEFAULT_TARGET": "measurements",
    "Layout": "layout",
    "builtin_layouts": "layout",
    "load_layout": "layout",
    "parse_layout": "layout",
    "read_measurements": "tables",
    "read_joint_file": "tables",
    "write_measurements": "tables",
    "write_poses": "tables",
    "write_table": "tables",
    "Targets": "targets",
    "read_target_file": "targets",
    "DataWarning": "checks",
    "check_enough_poses": "checks",
    "check_joint_limits": "checks",
    "concat_measurements": "splits",
    "calibration_split": "splits",
    "experiment_split": "splits",
}

__all__ = list(_API)


def __getattr__(name):
    """Import a public name of the sub-package on first use."""
    if name in _API:
        import importlib

        value = getattr(importlib.import_module(f".{_API[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'armcal.data' has no attribute {name!r}")
