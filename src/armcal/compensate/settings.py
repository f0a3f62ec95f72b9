"""Settings of a compensation and the statuses of its rows.

:class:`CompensationSettings` is frozen, validated on construction, rejects unknown keys and names
the valid ones; :class:`Status` lists the outcomes a row can have (module docstring of
:mod:`armcal.compensate`: the order they are checked in).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from enum import Enum

import numpy as np

from armcal.errors import ArmcalError

__all__ = ["Status", "STATUSES", "JACOBIANS", "CompensationSettings", "resolve_settings"]


class Status(str, Enum):
    """Outcome of one compensated row; the values are the ``status`` strings of the output file."""

    OK = "ok"
    UNREACHABLE = "unreachable"
    JOINT_LIMITS = "joint_limits"
    BRANCH_CHANGE = "branch_change"
    NOT_CONVERGED = "not_converged"
    CONFIGURATION_CHANGE = "configuration_change"
    UNCERTAIN = "uncertain"


STATUSES = tuple(s.value for s in Status)
JACOBIANS = ("auto", "model", "skeleton")


def is_number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float))


def is_count(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, np.integer))


@dataclass(frozen=True)
class CompensationSettings:
    """Settings of :func:`compensate_poses` and :func:`compensate_program`; :meth:`from_dict`
    rejects unknown keys and construction rejects bad values.

    Attributes:
        max_iterations: LM iterations per row.
        tol_mm, tol_deg: a row is met when the predicted residual is below both (mm, deg).
        max_joint_change_deg: a solution that moved any joint farther than this from its start
            is refused as ``branch_change`` (deg).
        jacobian: ``"auto"``, ``"model"`` or ``"skeleton"`` (see the module docstring).
        orientation_weight: mm per rad of orientation error in the LM cost.
        chunk_size: rows solved at once (bounds memory on large batches).
        unreachable_mm, unreachable_deg: a stalled row farther than this is ``unreachable``,
            closer ``not_converged``.
        ik_seeds: starts of the numerical geometric IK for rows without start joints (arms
            without a closed form, position-only rows, poses next to an edge or a singularity):
            a count of nearest table poses, or (S, 6) joint vectors (rad), see :func:`nominal_ik`.
        seed: seeds the IK's table of random configurations.
        max_r95_mm: a solved row whose 95 % position uncertainty radius (``pos_r95_mm``, mm) is
            above this is refused as ``uncertain``; None (default): no limit.
        uncertainty: write the model's 95 % position radius ``pos_r95_mm`` beside each served row
            (default True, where the model has an uncertainty model); False leaves the column
            out: a real-time caller saves the GP's variance, O(n²) in its n training poses per
            target (docs/performance-notes.md).
        hold_joints: joints (1-based numbers, as ``--hold-joint``) kept where the start joints put
            them (home's value for rows without start joints), bit for bit: a linear track or any
            other redundant axis the cell does not want moved. Default none.
    """

    max_iterations: int = 20  # the model's own Jacobian meets the tolerances in ≤ 4 steps, the skeleton's gains ~3 digits a step
    tol_mm: float = 1e-4  # 0.1 µm: far below any arm's repeatability, above the float noise of a smooth model
    tol_deg: float = 1e-5  # the same 0.1 µm at ~0.6 m of lever
    max_joint_change_deg: float = 20.0  # a compensation moves joints by hundredths of a degree; 20° is another solution
    jacobian: str = "auto"
    orientation_weight: float = 1000.0  # 1 rad weighs as 1 m: the reach of a metre-sized arm
    chunk_size: int = 16384  # rows per solve: the model's Jacobian predicts twelve poses per row (~200,000 at most)
    unreachable_mm: float = 1.0  # a stall a millimetre away is not numerical: the pose is out of reach
    unreachable_deg: float = 1.0
    ik_seeds: int | tuple = 32
    seed: int = 0
    max_r95_mm: float | None = None
    uncertainty: bool = True
    hold_joints: tuple = ()

    def __post_init__(self):
        held = self.hold_joints
        if isinstance(held, (str, bool)) or not isinstance(held, (tuple, list)) or not all(is_count(k) and k >= 1 for k in held) or len(set(held)) != len(held):
            raise ArmcalError(f"hold_joints: expected distinct joint numbers from 1 (e.g. (7,) or [1]), found {held!r}")
        object.__setattr__(self, "hold_joints", tuple(sorted(int(k) for k in held)))
        if not isinstance(self.uncertainty, bool):
            raise ArmcalError(f"uncertainty: expected true or false, found {self.uncertainty!r}")
        if self.max_r95_mm is not None and not self.uncertainty:
            raise ArmcalError("max_r95_mm refuses rows by their pos_r95_mm, which uncertainty=False leaves out: drop one of the two")
        if self.max_r95_mm is not None and (not is_number(self.max_r95_mm) or not self.max_r95_mm > 0 or not math.isfinite(self.max_r95_mm)):
            raise ArmcalError(f"max_r95_mm: expected a positive number of mm or None, found {self.max_r95_mm!r}")
        for name in ("max_iterations", "chunk_size"):
            v = getattr(self, name)
            if not is_count(v) or v < 1:
                raise ArmcalError(f"{name}: expected a positive integer, found {v!r}")
        for name in ("tol_mm", "tol_deg", "max_joint_change_deg", "orientation_weight", "unreachable_mm", "unreachable_deg"):
            v = getattr(self, name)
            if not is_number(v) or not v > 0 or not math.isfinite(v):
                raise ArmcalError(f"{name}: expected a positive number, found {v!r}")
        if self.jacobian not in JACOBIANS:
            raise ArmcalError(f"jacobian: expected one of {', '.join(JACOBIANS)}, found {self.jacobian!r}")
        if not is_count(self.seed) or self.seed < 0:
            raise ArmcalError(f"seed: expected a non-negative integer, found {self.seed!r}")
        if is_count(self.ik_seeds):
            if self.ik_seeds < 1:
                raise ArmcalError(f"ik_seeds: expected at least 1, found {self.ik_seeds!r}")
            return
        s = np.asarray(self.ik_seeds, dtype=np.float64) if not isinstance(self.ik_seeds, (str, bool)) else np.zeros(0)
        if s.ndim != 2 or len(s) < 1:
            raise ArmcalError(f"ik_seeds: expected a count or an (S, 6) array of joint angles in rad, found {self.ik_seeds!r}")
        object.__setattr__(self, "ik_seeds", tuple(tuple(float(x) for x in row) for row in s))

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        """Names of all settings."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_dict(cls, d: dict, base: "CompensationSettings | None" = None) -> "CompensationSettings":
        """Settings from a dict (e.g. keyword arguments or JSON), starting from ``base`` (the
        defaults when None).

        Raises:
            ArmcalError: for unknown keys (the message names them and the valid keys) or bad values.
        """
        if not isinstance(d, dict):
            raise ArmcalError(f"compensation settings: expected a mapping of setting → value, found {type(d).__name__}")
        unknown = sorted(set(d) - set(cls.keys()))
        if unknown:
            raise ArmcalError(f"unknown compensation setting(s) {', '.join(map(str, unknown))}; valid settings are {', '.join(cls.keys())}")
        return replace(base if base is not None else cls(), **d)

    def to_dict(self) -> dict:
        """JSON-safe dict; ``CompensationSettings.from_dict(s.to_dict()) == s``."""
        d = asdict(self)
        d["hold_joints"] = list(self.hold_joints)
        if isinstance(self.ik_seeds, tuple):
            d["ik_seeds"] = [list(row) for row in self.ik_seeds]
        return d


_DEFAULTS = CompensationSettings()


def resolve_settings(settings, options: dict) -> CompensationSettings:
    """``settings`` (a :class:`CompensationSettings`, a dict or None) overridden by keyword ``options``."""
    if settings is None:
        base = _DEFAULTS  # frozen and validated once
    elif isinstance(settings, CompensationSettings):
        base = settings
    elif isinstance(settings, dict):
        base = CompensationSettings.from_dict(settings)
    else:
        raise ArmcalError(f"settings: expected CompensationSettings or a dict, found {type(settings).__name__}")
    return CompensationSettings.from_dict(options, base) if options else base
