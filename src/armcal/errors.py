"""Error types armcal raises for bad input; the CLI prints them as one line and exits non-zero."""

from __future__ import annotations

__all__ = ["ArmcalError", "DataError", "PoorFitError", "PooledGroupsError", "RobotFileError", "ModelFileError"]


class ArmcalError(ValueError):
    """Bad input: the message says what was expected, what was found and how to fix it."""


class DataError(ArmcalError):
    """A measurement or target file that cannot be used as it is."""


class PoorFitError(DataError):
    """A fit that did not converge, or left residuals no robot and tracker produce: nothing is written."""


class PooledGroupsError(DataError):
    """Rows under one session and target label that fit the robot in stretches but not together:
    tracker stations or probe mounts pooled without labels."""


class RobotFileError(ArmcalError):
    """A robot file (TOML) that is missing, malformed or physically impossible."""


class ModelFileError(ArmcalError):
    """A model directory that is missing, damaged or written by an incompatible armcal."""
