"""Arm configurations: the shoulder, elbow and wrist flags a controller keeps, as its vendor names them.

A six-axis arm with a spherical (or UR-style offset) wrist reaches most poses in up to eight ways;
the three flags say which. Each flag is the sign of one quantity of the joints, and it changes
exactly where the arm passes the matching singularity (shoulder: wrist point on axis 1; elbow:
arm stretched or folded; wrist: axes 4 and 6 aligned). Flags are ``+1`` (the first name of a
pair), ``−1`` (the second) or ``0`` (on the singularity itself, where the flag is undefined).

Families (:data:`FAMILIES`; a robot's family is the ``configuration`` key of its robot file,
else guessed from its name, see :func:`configuration_family`):

``"staubli"`` (Stäubli VAL3 ``config``: ``shoulder``, ``elbow``, ``wrist``):

* ``righty`` / ``lefty`` — sign of ``p_w · x₁``: the wrist centre ``p_w`` (origin of DH frame 5,
  base frame, mm) projected on the x axis of DH frame 1 (the horizontal direction joint 1 points
  the arm to). ``righty`` when the wrist centre lies in front of axis 1 (``> 0``), as at the
  home pose ``(0, 0, 90, 0, 90, 0)°``.
* ``epositive`` / ``enegative`` — sign of joint 3 (controller angle, wrapped into ±180°).
* ``wpositive`` / ``wnegative`` — sign of joint 5 (wrapped into ±180°).

``"ur"`` (Universal Robots; the eight solutions of the analytic UR inverse kinematics,
ur_kinematics / Hawkins 2013: two for ``q1``, then two for ``q5 = ±acos(…)``, then two for
``q3 = ±acos(…)``):

* ``shoulder_right`` / ``shoulder_left`` — sign of ``p_w · x₁`` (``p_w`` = origin of DH frame 5,
  the ``p05`` of ur_kinematics; ``x₁ = (cos q1, sin q1, 0)``): the two ``q1`` solutions. With the
  UR's negative ``a2``, ``a3`` the arm reaches along ``−x₁`` at ``q2 = 0``; there the shoulder
  offset ``d4`` lies to the left of the reach direction: ``shoulder_left`` (``p_w · x₁ < 0``).
* ``elbow_up`` / ``elbow_down`` — sign of ``−sin q3 · sign(p_w · x₁)``: the elbow above (up) or
  below the line from shoulder to wrist in the arm's plane, whichever side the arm reaches to
  (the ``±acos`` of ``q3``).
* ``wrist_up`` / ``wrist_down`` — sign of ``sin q5`` (the ``±acos`` of ``q5``).

The UR home ``(0, −90, 90, −90, −90, 0)°`` is ``shoulder_left,elbow_up,wrist_down``.

A configuration is written as the comma-separated flag names, e.g.
``righty,epositive,wpositive``; a subset (``lefty`` alone) leaves the other flags free.
"""

from __future__ import annotations

import math

import numpy as np
from armcal.errors import ArmcalError
from armcal.geometry.kinematics import FEW_ROWS, forward_kinematics_numpy, frame_vectors_numpy

__all__ = ["FAMILIES", "configuration_family", "configuration_flags", "configuration_names", "parse_configuration", "matches_configuration"]

FAMILIES: dict[str, tuple[tuple[str, str], ...]] = {
    "staubli": (("righty", "lefty"), ("epositive", "enegative"), ("wpositive", "wnegative")),
    "ur": (("shoulder_right", "shoulder_left"), ("elbow_up", "elbow_down"), ("wrist_up", "wrist_down")),
}


def configuration_family(robot) -> str | None:
    """The configuration family of a :class:`~armcal.model.robot.Robot`: its ``configuration``
    key, else ``"staubli"`` / ``"ur"`` from a name starting so (a six-axis revolute arm only: a
    TX2-90L on a track is no six-axis Stäubli), else None (no named flags)."""
    fam = getattr(robot, "configuration", None)
    if fam is not None:
        if fam not in FAMILIES:
            raise ArmcalError(f"robot {robot.name!r}: unknown configuration family {fam!r}; expected one of {', '.join(FAMILIES)}")
        return fam
    if getattr(robot, "n_joints", 6) != 6 or getattr(robot, "prismatic", None) is not None:
        return None
    name = str(robot.name).lower()
    if name.startswith("staubli"):
        return "staubli"
    if name.startswith("ur") and name[2:3].isdigit():
        return "ur"
    return None


def _wrap(x: np.ndarray) -> np.ndarray:
    """Angles wrapped into (−π, π] (rad)."""
    return x - 2.0 * math.pi * np.ceil((x - math.pi) / (2.0 * math.pi))


_TABLES: dict = {}  # id(robot) → (robot, its DH table): a Robot is frozen, so its table never changes


def _dh_table(robot):
    """``robot.dh_table()``, built once per robot object (several flag calls a target); shared."""
    hit = _TABLES.get(id(robot))
    if hit is None or hit[0] is not robot:  # the robot is held, so its id is not reused while cached
        if len(_TABLES) >= 16:
            _TABLES.pop(next(iter(_TABLES)))
        hit = _TABLES[id(robot)] = (robot, robot.dh_table())
    return hit[1]


def _shoulder_frames(q: np.ndarray, robot) -> tuple[np.ndarray, np.ndarray]:
    """``(p_w, x1)`` (..., 3): the origin of DH frame 5 (mm) and the x axis of DH frame 1 in the
    base frame: from the link frames for a few poses, else as two chains of vector products."""
    dh = _dh_table(robot)
    if q[..., 0].size <= FEW_ROWS:
        _, links = forward_kinematics_numpy(q, dh, robot.convention, return_links=True)
        return links[..., 4, :3, 3], links[..., 0, :3, 0]
    p_w = frame_vectors_numpy(q, dh, robot.convention, 5, _ORIGIN)[..., 0, :3]
    x1 = frame_vectors_numpy(q, dh, robot.convention, 1, _X_AXIS)[..., 0, :3]
    return p_w, x1


_ORIGIN, _X_AXIS = np.array([[0.0, 0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0, 0.0]])


def configuration_flags(q, robot, family: str | None = None) -> np.ndarray:
    """(..., 3) int8 shoulder, elbow, wrist flags (+1 / −1, 0 on the singularity) of joints ``q``.

    Args:
        q: (..., 6) joint angles (rad).
        robot: the :class:`~armcal.model.robot.Robot` (its DH table gives the wrist point).
        family: ``"staubli"`` or ``"ur"``; default :func:`configuration_family` of ``robot``.
    Returns:
        (..., 3) int8 flags; the definitions are in the module docstring.
    """
    family = configuration_family(robot) if family is None else family
    if family not in FAMILIES:
        raise ArmcalError(f"robot {robot.name!r} has no configuration family (set configuration = \"staubli\" or \"ur\" in its robot file)")
    q = np.asarray(q, dtype=np.float64)
    p_w, x1 = _shoulder_frames(q, robot)  # p_w: the wrist centre / UR p05 (mm)
    return flags_from_frames(q, p_w, x1, family)


def flags_from_frames(q: np.ndarray, p_w: np.ndarray, x1: np.ndarray, family: str) -> np.ndarray:
    """(..., 3) int8 flags of :func:`configuration_flags` from joints ``q`` (..., 6) rad and the
    frames they need, ``p_w`` (the origin of DH frame 5, mm) and ``x1`` (the x axis of DH frame 1)
    (..., 3) in the base frame: for a caller that already holds the link frames of ``q``."""
    out = np.empty(q.shape[:-1] + (3,), dtype=np.int8)
    out[..., 0] = shoulder = np.sign((p_w * x1).sum(-1))
    if family == "staubli":
        out[..., 1:] = np.sign(_wrap(q[..., 2::2]))  # joints 3 and 5
    else:
        out[..., 1] = -np.sign(np.sin(q[..., 2])) * shoulder
        out[..., 2] = np.sign(np.sin(q[..., 4]))
    return out


def configuration_names(flags, family: str) -> np.ndarray:
    """(...,) object array of configuration text (``"righty,epositive,wpositive"``) of (..., 3)
    flags; a zero flag (singular) is left out."""
    f = np.asarray(flags)
    flat = np.sign(f.reshape(-1, 3)).astype(np.int64)
    return _name_table(family)[(flat + 1) @ _CODE].reshape(f.shape[:-1])


_CODE = np.array([9, 3, 1])
_NAME_TABLES: dict = {}  # family → its 27 texts (FAMILIES is constant)


def _name_table(family: str) -> np.ndarray:
    """(27,) object array: every sign triple's text of ``family``, indexed by Σ (sign + 1)·3^(2−k); built once."""
    table = _NAME_TABLES.get(family)
    if table is None:
        names = FAMILIES[family]
        table = np.empty(27, dtype=object)
        for code in range(27):
            row = (code // 9 - 1, code // 3 % 3 - 1, code % 3 - 1)
            table[code] = ",".join(names[k][0 if v > 0 else 1] for k, v in enumerate(row) if v != 0)
        table.flags.writeable = False
        _NAME_TABLES[family] = table
    return table


def parse_configuration(text, family: str | None) -> np.ndarray:
    """(3,) int8 flags of a configuration text (comma- or space-separated flag names, any subset,
    any order; ``""`` → all free = 0). Raises :class:`ArmcalError` naming the valid flags."""
    text = "" if text is None else str(text).strip()
    flags = np.zeros(3, dtype=np.int8)
    if not text:
        return flags
    if family not in FAMILIES:
        raise ArmcalError(f"a configuration ({text!r}) was asked for, but the robot has no configuration family: armcal names the configurations "
                          "of Staubli and UR arms (configuration = \"staubli\" or \"ur\" in such an arm's robot file); for another arm leave the "
                          "configuration out (the solution nearest --home) or give start joints q1…q6, whose configuration is kept")
    lookup = {n: (k, 1 if j == 0 else -1) for k, pair in enumerate(FAMILIES[family]) for j, n in enumerate(pair)}
    for word in text.replace(",", " ").split():
        if word.lower() not in lookup:
            valid = " / ".join("|".join(p) for p in FAMILIES[family])
            raise ArmcalError(f"unknown configuration flag {word!r} for a {family} arm; expected {valid}")
        k, v = lookup[word.lower()]
        if flags[k] not in (0, v):
            raise ArmcalError(f"configuration {text!r} names both {FAMILIES[family][k][0]} and {FAMILIES[family][k][1]}")
        flags[k] = v
    return flags


def matches_configuration(flags, requested) -> np.ndarray:
    """(...,) ``flags`` (..., 3) agree with ``requested`` (..., 3) on every flag it fixes (non-zero)."""
    f, r = np.asarray(flags), np.asarray(requested)
    return ((r == 0) | (f == r)).all(axis=-1)
