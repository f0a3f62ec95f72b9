"""Are the measurements consistent with the robot? A check before any fit, blind to base and tool.

A campaign read with the wrong units or conventions can still be fitted: LM finds *some* base
and tool and may even report convergence (quaternions stored x, y, z, w but read w, x, y, z left
30° orientation errors after a "converged" fit of real UR10 data). This module compares the data
with the nominal forward kinematics through quantities that do not depend on the unknown base
frame ``B`` and tool frame ``T`` of each (session, target) group, with ``R_meas = B·R_flange·T``:

* **orientation**: the relative rotation of two poses, ``R_meas_iᵀ·R_meas_j = Tᵀ·(R_iᵀ·R_j)·T``,
  has the rotation vector of the nominal ``R_iᵀ·R_j`` (flange rotations from nominal FK) turned by
  the one tool rotation ``Tᵀ``. The check fits that rotation (Kabsch on the rotation vectors) and
  reports the median of ``‖v_meas − Tᵀ·v_nominal‖`` (deg). The angle alone is not enough: it is
  the same for ``R`` and ``Rᵀ``, and every wrong quaternion order that matters is an ``Rᵀ`` up to
  fixed frames (the others are absorbed by the base and tool and do no harm).
* **position**: the distance of two measured points, ``‖p_i − p_j‖``, is that of the nominal
  target points ``‖f_i − f_j + (R_i − R_j)·t‖`` (base-free); the tool lever ``t`` (mm, flange
  frame) is fitted within ±1 m and the median ``|Δ distance|`` (mm) reported.

Both use a few thousand seeded random pairs and medians, so a few bad readings do not matter.
A real arm (errors of a few mm and ≤ 0.5°) and tracker give ≈ 1 mm and ≈ 0.1°; the paper's
virtual arm (every DH angle 1° off, every length +0.5 %) ≈ 13 mm and ≈ 6°; every unit or
convention mix-up tried gives hundreds of mm or tens of degrees, except an inverted or wrongly
ordered orientation on a campaign with a narrow range of tool orientations (Series C: 3°). So
data are refused when a quantity is beyond its limit, or when another reading of the same file
(joints in the other unit, positions in m or mm, the other quaternion order, another Euler
sequence or angle unit) makes it :data:`BETTER_RATIO` times more consistent: the error names
that reading as the fix, or says plainly that none of them helps.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from armcal.data.measurements import Measurements
from armcal.errors import DataError, PooledGroupsError
from armcal.geometry.kinematics import forward_kinematics
from armcal.geometry.rotations import so3_log
from armcal.model.robot import Robot

__all__ = ["Consistency", "check_consistency", "consistency", "POSITION_LIMIT_MM", "ORIENTATION_LIMIT_DEG", "BETTER_RATIO"]

POSITION_LIMIT_MM = 50.0
"""Median |Δ distance| beyond which positions do not belong to the robot: a real arm gives ≈ 1 mm,
the paper's grossly perturbed virtual arm 13 mm, unit mix-ups ≥ 300 mm."""
POSITION_LIMIT_SHARE = 0.1
"""The same median as a share of the median measured distance, beyond which positions do not
belong to the robot: ≈ 0.1 % on a real arm, 1.6 % on the paper's virtual arm; positions in m with
joints in rad read as deg (both collapse, so the millimetres look small): ≈ 700 %."""
ORIENTATION_LIMIT_DEG = 10.0
"""Median relative-rotation residual beyond which orientations do not belong to the robot: a real
arm gives ≈ 0.1–0.2° (≤ 1° for errors ≤ 0.5° a pose), the paper's virtual arm ≈ 6°, mix-ups ≥ 20°."""
BETTER_RATIO = 10.0
"""Another reading of the file this many times more consistent is taken as the right one
(Series C read with a wrong quaternion order or Euler sequence: 30–40 times)."""
N_PAIRS = 3000  # enough for medians to ±2 %, a few milliseconds of work
_MAX_ROWS = 1000  # rows the pairs are drawn from (seeded): bounds the work on large campaigns
MIN_GROUP_POSES = 10  # fewer poses in a (session, target) group: too few pairs to judge, skipped
_TOOL_BOUND_MM = 1000.0  # a tool lever beyond a metre is no tool; keeps garbage from fitting
_MAX_PAIR_ANGLE = math.radians(150.0)  # rotation vectors near π flip sign: such pairs are left out
_EULER_SEQUENCES = tuple("".join(p) for p in itertools.permutations("XYZ")) + ("XYX", "XZX", "YXY", "YZY", "ZXZ", "ZYZ")
_EULER_SEQUENCES = _EULER_SEQUENCES + tuple(s.lower() for s in _EULER_SEQUENCES)


@dataclass(frozen=True)
class Consistency:
    """How well a campaign agrees with a robot's nominal kinematics, base and tool left free.

    Attributes:
        position_mm: median |Δ distance| of measured vs nominal pose pairs (mm), tool lever fitted.
        position_share: that median over the median measured distance.
        orientation_deg: median relative-rotation residual (deg), tool rotation fitted; None for a
            position-only campaign.
        pairs: the number of pose pairs compared (0: too few poses to judge).
    """

    position_mm: float
    position_share: float
    orientation_deg: float | None
    pairs: int

    @property
    def score(self) -> float:
        """The largest figure in units of its limit (≤ 1: consistent)."""
        s = max(self.position_mm / POSITION_LIMIT_MM, self.position_share / POSITION_LIMIT_SHARE)
        return s if self.orientation_deg is None else max(s, self.orientation_deg / ORIENTATION_LIMIT_DEG)

    @property
    def ok(self) -> bool:
        """Every figure within its limit (:data:`POSITION_LIMIT_MM`, :data:`POSITION_LIMIT_SHARE`,
        :data:`ORIENTATION_LIMIT_DEG`)."""
        return self.score <= 1.0

    def describe(self) -> str:
        """The figures in words, e.g. ``positions agree to 0.74 mm, orientations to 0.10°``."""
        text = f"positions agree to {self.position_mm:.3g} mm"
        return text if self.orientation_deg is None else f"{text}, orientations to {self.orientation_deg:.2g}°"


# ----------------------------------------------------------------------------------------------
# The two invariants on pose pairs


@dataclass(frozen=True)
class _Pairs:
    """Pose pairs ``(i, j)`` within one (session, target) group each, ``g`` the group of the pair."""

    i: np.ndarray
    j: np.ndarray
    g: np.ndarray

    def __len__(self) -> int:
        return len(self.i)


def _pairs(meas: Measurements, n_pairs: int, seed: int) -> _Pairs:
    """Seeded random pairs of distinct rows, each within a group of ≥ MIN_GROUP_POSES rows."""
    rng = np.random.default_rng(seed)
    keys = np.array([f"{s}\x00{t}" for s, t in zip(meas.session, meas.target)], dtype=object)
    _, group = np.unique(keys, return_inverse=True)
    sizes = np.bincount(group)
    rows = np.flatnonzero(sizes[group] >= MIN_GROUP_POSES)
    if len(rows) == 0:
        return _Pairs(np.zeros(0, int), np.zeros(0, int), np.zeros(0, int))
    i = rng.choice(rows, size=n_pairs)
    members = [np.flatnonzero(group == k) for k in range(len(sizes))]
    j = np.array([members[group[a]][rng.integers(sizes[group[a]])] for a in i])
    keep = i != j
    return _Pairs(i[keep], j[keep], group[i[keep]])


def _flange(robot: Robot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nominal flange rotations (n, 3, 3) and positions (n, 3) in mm, base frame."""
    F = forward_kinematics(torch.as_tensor(q, dtype=torch.float64), robot.dh_table(), robot.convention, prismatic=robot.prismatic).numpy()
    return F[:, :3, :3], F[:, :3, 3]


def _relative_rotvecs(R: np.ndarray, pairs: _Pairs) -> np.ndarray:
    """(k, 3) rotation vectors (rad) of ``R_iᵀ·R_j`` for each pair."""
    M = np.swapaxes(R[pairs.i], -1, -2) @ R[pairs.j]
    return so3_log(torch.as_tensor(M)).numpy()


def _kabsch(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The rotation ``Q`` minimising ``Σ w·‖a − Q·b‖²``."""
    H = (b * w[:, None]).T @ a
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


def _orientation_residual(v_meas: np.ndarray, v_nom: np.ndarray, pairs: _Pairs) -> float:
    """Median ``‖v_meas − Q_g·v_nom‖`` (deg), ``Q_g`` fitted per group (three reweighted rounds)."""
    ok = (np.linalg.norm(v_meas, axis=1) < _MAX_PAIR_ANGLE) & (np.linalg.norm(v_nom, axis=1) < _MAX_PAIR_ANGLE)
    res = []
    for g in np.unique(pairs.g):
        rows = ok & (pairs.g == g)
        a, b = v_meas[rows], v_nom[rows]
        if len(a) < 3:
            continue
        w = np.ones(len(a))
        for _ in range(3):
            r = np.linalg.norm(a - b @ _kabsch(a, b, w).T, axis=1)
            w = 1.0 / np.maximum(r, np.median(r) + 1e-12)
        res.append(r)
    return math.degrees(float(np.median(np.concatenate(res)))) if res else 0.0


def _position_residual(P: np.ndarray, R: np.ndarray, f: np.ndarray, pairs: _Pairs) -> tuple[float, float]:
    """(median ``|‖p_i − p_j‖ − ‖f_i − f_j + (R_i − R_j)·t‖|`` in mm, that median over the median
    measured distance), the lever ``t`` (mm, flange frame) fitted per group within ±1 m."""
    res, dist = [], []
    for g in np.unique(pairs.g):
        i, j = pairs.i[pairs.g == g], pairs.j[pairs.g == g]
        d_meas = np.linalg.norm(P[i] - P[j], axis=1)
        df, dR = f[i] - f[j], R[i] - R[j]

        def resid(t, d_meas=d_meas, df=df, dR=dR):
            return np.linalg.norm(df + dR @ t, axis=1) - d_meas

        def jac(t, df=df, dR=dR):
            u = df + dR @ t
            return np.einsum("ki,kij->kj", u / np.maximum(np.linalg.norm(u, axis=1), 1e-9)[:, None], dR)

        fit = least_squares(resid, np.zeros(3), jac=jac, bounds=(-_TOOL_BOUND_MM, _TOOL_BOUND_MM), loss="soft_l1", f_scale=1.0)
        res.append(np.abs(resid(fit.x)))
        dist.append(d_meas)
    if not res:
        return 0.0, 0.0
    med = float(np.median(np.concatenate(res)))
    return med, med / max(float(np.median(np.concatenate(dist))), 1e-12)


# ----------------------------------------------------------------------------------------------
# Readings of the same file: the as-read one first, then the usual mistakes


def _joint_readings(meas: Measurements) -> dict[str | None, np.ndarray]:
    """Joint angles (rad) as read (None), as if the values were radians read as degrees ("rad")
    and degrees read as radians ("deg")."""
    return {None: meas.q, "rad": np.degrees(meas.q), "deg": np.radians(meas.q)}


def _position_readings(meas: Measurements) -> dict[str | None, np.ndarray]:
    """Positions (mm) as read (None), as if metres were read as mm ("m") and mm as metres ("mm")."""
    return {None: meas.position, "m": meas.position * 1000.0, "mm": meas.position / 1000.0}


def _euler_candidates(seq: str, units: str) -> list[tuple[str, str]]:
    """Other (sequence, units) readings of Euler angles, the likeliest first: the same letters
    in the other case (intrinsic ↔ extrinsic), the other unit, then every other sequence. Ties
    matter: sequences that differ by a cyclic change of axes fit equally well (the change is a
    fixed rotation, absorbed by base and tool), and the first one listed is named."""
    other_units = "rad" if units == "deg" else "deg"
    first = [(seq.swapcase(), units), (seq, other_units), (seq.swapcase(), other_units)]
    rest = [(s, u) for u in (units, other_units) for s in _EULER_SEQUENCES]
    return [c for c in dict.fromkeys(first + rest) if c != (seq, units)]


def _orientation_readings(meas: Measurements) -> dict[str | None, np.ndarray]:
    """Rotations as read (None), inverted ("inverted": every wrong quaternion order that matters,
    a column-major matrix), and for Euler angles the other sequences and angle units
    (``"SEQ deg"``), from the angles recovered with the sequence the file was read with."""
    R = meas.rotation
    out = {None: R, "inverted": np.swapaxes(R, -1, -2)}
    seq, units = meas.meta.get("euler_sequence"), meas.meta.get("euler_units", "deg")
    if meas.meta.get("orientation") == "euler" and seq:
        raw = Rotation.from_matrix(R).as_euler(seq, degrees=units == "deg")
        for s, u in _euler_candidates(seq, units):
            out[f"{s} {u}"] = Rotation.from_euler(s, raw, degrees=u == "deg").as_matrix()
    return out


def _pick(scores: dict):
    """The reading to believe, from its score (≤ 1: consistent): the as-read one (the first key)
    unless another is consistent and the as-read one is not, or the other is :data:`BETTER_RATIO`
    times better. Among near ties (2 %) the earlier, likelier reading wins."""
    first = next(iter(scores))
    low = min(scores.values())
    best = next(k for k, v in scores.items() if v <= 1.02 * low)
    if scores[best] <= 1.0 and (scores[first] > 1.0 or scores[best] * BETTER_RATIO <= scores[first]):
        return best
    return first


@dataclass(frozen=True)
class _Verdict:
    """The as-read figures, the reading believed (joints, positions, orientation keys) and its figures."""

    as_read: Consistency
    reading: tuple
    fixed: Consistency


def _judge_joints(meas: Measurements, robot: Robot, q: np.ndarray, pairs: _Pairs, orient: dict) -> tuple[str | None, str | None, Consistency, Consistency]:
    """For joints ``q`` (rad): the position and orientation readings believed, their figures and
    the as-read figures. Positions do not depend on the orientation reading, nor the reverse."""
    Rf, f = _flange(robot, q)
    pos = {k: _position_residual(P, Rf, f, pairs) for k, P in _position_readings(meas).items()}
    pk = _pick({k: max(mm / POSITION_LIMIT_MM, share / POSITION_LIMIT_SHARE) for k, (mm, share) in pos.items()})
    ori = {None: None}
    if orient:
        v_nom = _relative_rotvecs(Rf, pairs)
        ori = {k: _orientation_residual(v, v_nom, pairs) for k, v in orient.items()}
    ok = _pick({k: v / ORIENTATION_LIMIT_DEG for k, v in ori.items()}) if orient else None
    n = len(pairs)
    return pk, ok, Consistency(*pos[pk], ori[ok], n), Consistency(*pos[None], ori[None], n)


def _judge(meas: Measurements, robot: Robot, pairs: _Pairs) -> _Verdict:
    """The reading to believe. The joints are re-read (in the other unit) only when the data as
    read do not fit whatever the position and orientation readings: on data that fit, a joint
    reading in the wrong unit is always far worse (the arm's motions change by 57 times)."""
    orient = {k: _relative_rotvecs(R, pairs) for k, R in _orientation_readings(meas).items()} if meas.has_orientation else {}
    joints = _joint_readings(meas)
    per_joint = {None: _judge_joints(meas, robot, joints[None], pairs, orient)}
    if not per_joint[None][2].ok:
        per_joint.update({k: _judge_joints(meas, robot, q, pairs, orient) for k, q in joints.items() if k is not None})
    jk = _pick({k: v[2].score for k, v in per_joint.items()})
    pk, ok, fixed, _ = per_joint[jk]
    return _Verdict(per_joint[None][3], (jk, pk, ok), fixed)


def _sample(meas: Measurements, seed: int) -> Measurements:
    """At most :data:`_MAX_ROWS` rows of ``meas`` (seeded), in their order."""
    if meas.n <= _MAX_ROWS:
        return meas
    return meas.subset(np.sort(np.random.default_rng(seed).choice(meas.n, _MAX_ROWS, replace=False)))


def consistency(meas: Measurements, robot: Robot, *, n_pairs: int = N_PAIRS, seed: int = 0) -> Consistency:
    """The figures of ``meas`` as read against ``robot`` (see the module docstring); no verdict."""
    meas = _sample(meas, seed)
    pairs = _pairs(meas, n_pairs, seed)
    if not len(pairs):
        return Consistency(0.0, 0.0, None if not meas.has_orientation else 0.0, 0)
    Rf, f = _flange(robot, meas.q)
    ori = None
    if meas.has_orientation:
        ori = _orientation_residual(_relative_rotvecs(meas.rotation, pairs), _relative_rotvecs(Rf, pairs), pairs)
    return Consistency(*_position_residual(meas.position, Rf, f, pairs), ori, len(pairs))


# ----------------------------------------------------------------------------------------------
# The verdict in words


def _joint_fix(key: str, meta: dict) -> str:
    name = "radians" if key == "rad" else "degrees"
    if meta.get("native", True):
        return f"joint angles look like {name}: pass --joint-units {key}"
    return f"joint angles look like {name}: set units = '{key}' under [joints] in the layout (or pass --joint-units {key} if it gives none)"


def _position_fix(key: str, meta: dict) -> str:
    if key == "m":
        return "positions look like metres: convert them to mm, or read them with a layout whose [position] units = 'm'"
    return "positions look like millimetres: set units = 'mm' under [position] in the layout"


def _orientation_fix(key: str, meta: dict) -> str:
    form = meta.get("orientation")
    if key == "inverted" and form == "quaternion":
        order = meta.get("quat_order", "wxyz")
        if meta.get("native", True):
            return ("quaternions look like x,y,z,w (scalar last) in the columns qw, qx, qy, qz: read the file with a layout "
                    "whose [orientation] order = 'xyzw' (or the rotations are inverted: transpose them)")
        other = {"wxyz": "xyzw", "xyzw": "wxyz"}.get(order)
        if other:
            return f"quaternions look like {','.join(other)}: set order = '{other}' in the layout (or the rotations are inverted)"
        return f"the quaternion order '{order}' looks wrong (or the rotations are inverted): check order in the layout"
    if key == "inverted" and form == "matrix":
        return "rotation matrices look column-major (or inverted): give r11 … r33 row by row"
    if key == "inverted":
        return "the orientations look inverted (each rotation transposed): give the target's orientation in the tracker frame"
    seq, units = key.split()
    what = "intrinsic" if seq.isupper() else "extrinsic"
    return f"Euler angles look like sequence '{seq}' ({what}) in {units}: set sequence = '{seq}' and units = '{units}' under [orientation] in the layout"


def _refusal(meas: Measurements, robot: Robot, v: _Verdict) -> str:
    """The one-line refusal: what was found, and the fix (or that none of the usual ones helps)."""
    a = v.as_read
    jk, pk, ok = v.reading
    found = []
    if a.position_mm > POSITION_LIMIT_MM or a.position_share > POSITION_LIMIT_SHARE or pk or (jk and a.orientation_deg is None):
        small = a.position_mm <= POSITION_LIMIT_MM and a.position_share > POSITION_LIMIT_SHARE
        found.append(f"distances between poses differ from the robot's by {a.position_mm:.3g} mm" + (f", {a.position_share:.2g} times the measured distances" if small else "") + " (median)")
    if a.orientation_deg is not None and (a.orientation_deg > ORIENTATION_LIMIT_DEG or ok or jk):
        found.append(f"relative rotations between poses by {a.orientation_deg:.2g}° (median)")
    head = f"{meas.source}: the data do not fit robot {robot.name!r} as read ({' and '.join(found)})"
    if not v.fixed.ok or v.reading == (None, None, None):
        return (f"{head}, far beyond what an arm and a tracker give (limits {POSITION_LIMIT_MM:g} mm, {ORIENTATION_LIMIT_DEG:g}°); "
                "no change of joint units (deg, rad), position units (mm, m), quaternion order, rotation inversion or Euler "
                "sequence makes them fit: check that the file belongs to this robot, that its joint columns go base to flange "
                "and that the joint zeros match the robot file")
    fixes = [f for f in (jk and _joint_fix(jk, meas.meta), pk and _position_fix(pk, meas.meta), ok and _orientation_fix(ok, meas.meta)) if f]
    return f"{head}; {'; '.join(fixes)} (then {v.fixed.describe()})"


def check_consistency(meas: Measurements, robot: Robot, *, n_pairs: int = N_PAIRS, seed: int = 0) -> Consistency:
    """Refuse data that do not fit ``robot`` whatever the base and tool frames (module docstring).

    Args:
        meas: the campaign as read (its ``meta`` tells how: joint units, layout, orientation form).
        robot: the nominal robot (its DH table; its base and tool are not used).
        n_pairs: pose pairs drawn (seeded by ``seed``) among at most 1000 rows.
    Returns:
        The :class:`Consistency` figures of the data as read (``pairs`` = 0: too few poses per
        session and target to judge, nothing checked).
    Raises:
        DataError: one line with the figures found and the likely fix (the reading of the file
        that makes the data consistent), or saying that none of the usual fixes does.
    """
    meas = _sample(meas, seed)
    pairs = _pairs(meas, n_pairs, seed)
    if not len(pairs):
        return Consistency(0.0, 0.0, None if not meas.has_orientation else 0.0, 0)
    verdict = _judge(meas, robot, pairs)
    if verdict.reading == (None, None, None) and verdict.as_read.ok:
        return verdict.as_read
    blocked = _blocked(meas, robot, n_pairs, seed)
    if blocked is not None:  # every stretch of rows fits; together they do not: labels, not a convention
        raise PooledGroupsError(
            f"{meas.source}: the rows do not fit robot {robot.name!r} together ({verdict.as_read.describe()}, median) but every stretch of "
            f"{blocked[1]} consecutive rows does ({blocked[0].describe()}): they look like tracker stations or probe mounts pooled under one "
            "session and target label, not a unit or convention mix-up; label them (session and target columns), or import with "
            "--detect-sessions / --detect-targets")
    raise DataError(_refusal(meas, robot, verdict))


_BLOCKS = 8  # stretches a group is cut into for the per-stretch check


def _blocked(meas: Measurements, robot: Robot, n_pairs: int, seed: int) -> tuple[Consistency, int] | None:
    """The figures with pairs drawn within stretches of consecutive rows of each (session,
    target) group (and the stretch length) where those are consistent as read, else None."""
    keys = np.array([f"{s}\x00{t}" for s, t in zip(meas.session, meas.target)], dtype=object)
    block = np.zeros(meas.n, dtype=int)
    length = meas.n
    for key in dict.fromkeys(keys.tolist()):
        rows = np.flatnonzero(keys == key)
        size = max(2 * MIN_GROUP_POSES, math.ceil(len(rows) / _BLOCKS))
        block[rows] = np.arange(len(rows)) // size
        length = min(length, size)
    stretched = Measurements(q=meas.q, position=meas.position, rotation=meas.rotation, session=[f"{k}\x00{b}" for k, b in zip(keys, block)],
                             target=np.full(meas.n, "t", dtype=object), source=meas.source, meta=meas.meta)
    pairs = _pairs(stretched, n_pairs, seed)
    if not len(pairs):
        return None
    v = _judge(stretched, robot, pairs)
    return (v.as_read, length) if v.reading == (None, None, None) and v.as_read.ok else None
