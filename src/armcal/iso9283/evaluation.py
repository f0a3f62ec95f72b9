"""ISO 9283 pose accuracy and pose repeatability (clauses 7.2 and 7.3), and the standard's cube test.

For each commanded pose, visited in ``n`` cycles (attained positions ``(x_j, y_j, z_j)``,
orientations ``(a_j, b_j, c_j)``, j = 1…n; commanded ``(x_c, y_c, z_c)``, ``(a_c, b_c, c_c)``):

* barycentre ``x̄ = Σ x_j / n`` (likewise ȳ, z̄); **AP_x** = x̄ − x_c, AP_y, AP_z, and
  **AP_P** = √(AP_x² + AP_y² + AP_z²) (mm);
* ``l_j = ‖(x_j, y_j, z_j) − (x̄, ȳ, z̄)‖``, ``l̄ = Σ l_j / n``, ``S_l = √(Σ (l_j − l̄)² / (n − 1))``,
  **RP_l** = l̄ + 3 S_l (mm);
* **AP_a** = ā − a_c (likewise b, c) and **RP_a** = 3 S_a with ``S_a`` the sample standard
  deviation (n − 1) of the a_j (deg).

Orientation convention: ``a, b, c`` are roll, pitch, yaw about the **fixed** x, y, z axes of the
frame the poses are written in, ``R = Rz(c)·Ry(b)·Rx(a)`` (scipy's extrinsic ``"xyz"``), in degrees,
as :func:`armcal.geometry.rotations.matrix_to_rpy` returns them (b in [−90°, 90°]; a, c in
(−180°, 180°]). Angles wrap: each attained angle is taken as the commanded one plus the
difference wrapped into [−180°, 180°), so a pose commanded at a = 180° whose cycles read ±179.99°
averages correctly. Near b = ±90° (gimbal lock) a and c are ill-defined, as in the standard.
Quaternions in files are **w, x, y, z**.

Input table (:func:`read_cycles`, :func:`check_cycles`): one row per attained pose; columns
``pose`` (any names, e.g. P1…P5), ``cycle``, ``x_cmd, y_cmd, z_cmd`` and ``x, y, z`` (mm),
optionally ``qw_cmd, qx_cmd, qy_cmd, qz_cmd`` with ``qw, qx, qy, qz``, ``session`` (the tracker
placement, for ``frames``) and ``command`` (e.g. ``nominal`` / ``compensated``: each value is
reported on its own). Commanded and attained poses must be in one frame, or the attained ones in
the tracker frame and ``frames`` (a :class:`~armcal.model.geometric.GeometricModel`, e.g.
``armcal.calibrator.load(DIR).geometric_``) maps them into the robot base frame first.

:func:`cube_test` plays the standard's cube test (§6.2/6.3) on a virtual arm
(:class:`armcal.simulate.Truth`): P1 at the centre of a cube in the working space, P2–P5 on the
cube's diagonal plane at 10 % of that plane's diagonal from its corners, ``cycles`` cycles each
visiting P1→P5 in order (one approach direction), with nominal-IK joints and, given a
calibration, compensated joints as well.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from armcal.errors import ArmcalError, DataError
from armcal.geometry.rotations import matrix_to_quat, matrix_to_rpy, quat_to_matrix, rpy_to_matrix

__all__ = [
    "POSITION_COLUMNS",
    "COMMAND_COLUMNS",
    "JOINT_REPEATABILITY_DEG",
    "PoseCharacteristics",
    "rpy_deg",
    "pose_characteristics",
    "read_cycles",
    "check_cycles",
    "iso9283_report",
    "report_to_dict",
    "format_report",
    "cube_poses",
    "cube_test",
]

POSITION_COLUMNS = ("x", "y", "z")
COMMAND_COLUMNS = ("x_cmd", "y_cmd", "z_cmd")
QUAT_COLUMNS = ("qw", "qx", "qy", "qz")
QUAT_CMD_COLUMNS = ("qw_cmd", "qx_cmd", "qy_cmd", "qz_cmd")
QUAT_TOL = 1e-3  # |‖q‖ − 1| accepted: quaternions written with 4 decimals still pass
JOINT_REPEATABILITY_DEG = 5e-4
"""σ (deg) of the random joint error of each cycle on the virtual arm: about 0.005 mm per axis at
the tool of a metre-sized arm, so that with the tracker noise RP_l lands near the ±0.03–0.06 mm
datasheet repeatability of arms of the TX2-90 class."""
CUBE_EDGE_OF_REACH = 0.32  # cube edge / reach bound: 400 mm for the TX2-90L (reach 1250 mm)
CUBE_CENTRE_OF_REACH = 0.48  # cube centre's distance in front of the base / reach bound: 600 mm
# Where the default cube does not fit the arm (a reach bound is loose for a tall shoulder or
# offset links), the largest cube that does: edges down to 0.12 of the reach bound, each tried at
# centres nearer and farther than the default (ISO 9283 §6.2: the cube of maximum volume in the
# workspace's part of most use).
_CUBE_EDGES_OF_REACH = (CUBE_EDGE_OF_REACH, 0.28, 0.24, 0.20, 0.16, 0.12)
_CUBE_CENTRES_OF_REACH = (CUBE_CENTRE_OF_REACH, 0.42, 0.54, 0.36, 0.30)
PLANE_CORNER_FRACTION = 0.1  # P2–P5 lie 10 % of the plane's diagonal from its corners (§6.2)


# ----------------------------------------------------------------------------------------------
# The characteristics of one pose


@dataclass(frozen=True)
class PoseCharacteristics:
    """ISO 9283 pose accuracy (AP) and repeatability (RP) of one commanded pose.

    Attributes: AP_P, AP_x, AP_y, AP_z, RP_l in mm; AP_a, AP_b, AP_c, RP_a, RP_b, RP_c in deg
    (None without orientation); n the number of cycles.
    """

    AP_P: float
    AP_x: float
    AP_y: float
    AP_z: float
    AP_a: float | None
    AP_b: float | None
    AP_c: float | None
    RP_l: float
    RP_a: float | None
    RP_b: float | None
    RP_c: float | None
    n: int

    def to_dict(self) -> dict:
        return asdict(self)


def rpy_deg(R) -> np.ndarray:
    """(..., 3) fixed-axis roll a, pitch b, yaw c (deg) with ``R = Rz(c)·Ry(b)·Rx(a)`` of
    rotations (..., 3, 3)."""
    return np.degrees(matrix_to_rpy(torch.as_tensor(np.asarray(R, dtype=np.float64))).numpy())


def _wrap_deg(x: np.ndarray) -> np.ndarray:
    """Angles (deg) wrapped into [−180, 180)."""
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


def pose_characteristics(P_cmd, P, R_cmd=None, R=None) -> PoseCharacteristics:
    """AP and RP of one commanded pose from its ``n`` attained poses (ISO 9283 §7.2, §7.3).

    Args:
        P_cmd: (3,) commanded position (mm).
        P: (n, 3) attained positions (mm), n ≥ 2, in the frame of ``P_cmd``.
        R_cmd: (3, 3) commanded rotation, or None (position only).
        R: (n, 3, 3) attained rotations (with ``R_cmd``).
    Returns:
        :class:`PoseCharacteristics` (angles in deg, see the module docstring for a, b, c).
    """
    P = np.asarray(P, dtype=np.float64)
    P_cmd = np.asarray(P_cmd, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or P_cmd.shape != (3,):
        raise DataError(f"expected a (3,) commanded and (n, 3) attained positions in mm, found {P_cmd.shape} and {P.shape}")
    n = len(P)
    if n < 2:
        raise DataError(f"a pose needs at least 2 cycles for its repeatability, found {n}")
    ap = P.mean(axis=0) - P_cmd
    l = np.linalg.norm(P - P.mean(axis=0), axis=1)
    rp_l = float(l.mean() + 3.0 * l.std(ddof=1))
    ang: list = [None] * 6
    if R_cmd is not None and R is not None:
        d = _wrap_deg(rpy_deg(R) - rpy_deg(R_cmd))  # (n, 3): a_j − a_c, unwrapped round a_c
        ang = [*(float(v) for v in d.mean(axis=0)), *(float(v) for v in 3.0 * d.std(axis=0, ddof=1))]
    return PoseCharacteristics(
        AP_P=float(np.linalg.norm(ap)), AP_x=float(ap[0]), AP_y=float(ap[1]), AP_z=float(ap[2]),
        AP_a=ang[0], AP_b=ang[1], AP_c=ang[2], RP_l=rp_l, RP_a=ang[3], RP_b=ang[4], RP_c=ang[5], n=n,
    )


# ----------------------------------------------------------------------------------------------
# Reading and checking the cycles


def read_cycles(path) -> pd.DataFrame:
    """The table of a cycles file (``.csv`` / ``.txt`` or ``.parquet`` / ``.pq``), checked with
    :func:`check_cycles`; DataError naming the file when it cannot be used."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found (expected a CSV or Parquet table of ISO 9283 cycles)")
    suffix = path.suffix.lower()
    try:
        if suffix in (".parquet", ".pq"):
            df = pd.read_parquet(path)
        elif suffix in (".csv", ".txt"):
            df = pd.read_csv(path, skipinitialspace=True, dtype={"pose": str, "command": str, "session": str})
        else:
            raise DataError(f"{path}: unsupported file type {path.suffix!r}; expected .csv, .txt, .parquet or .pq")
    except DataError:
        raise
    except Exception as exc:  # pandas / pyarrow raise several types for damaged files
        raise DataError(f"{path}: cannot read the table ({type(exc).__name__}: {str(exc).strip().splitlines()[0] if str(exc).strip() else ''})") from None
    df.columns = [str(c).strip() for c in df.columns]
    check_cycles(df, str(path))
    return df


def _numbers(df: pd.DataFrame, cols, source: str) -> np.ndarray:
    try:
        a = df[list(cols)].apply(pd.to_numeric, errors="raise").to_numpy(dtype=np.float64)
    except (ValueError, TypeError):
        raise DataError(f"{source}: columns {', '.join(cols)} must be numbers") from None
    bad = ~np.all(np.isfinite(a), axis=1)
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        raise DataError(f"{source}: row {r + 1}: {', '.join(cols)} has a missing or non-finite value; {int(bad.sum())} row(s) affected")
    return a


def _rotations(df: pd.DataFrame, cols, source: str) -> np.ndarray:
    q = _numbers(df, cols, source)
    norm = np.linalg.norm(q, axis=1)
    bad = np.abs(norm - 1.0) > QUAT_TOL
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        raise DataError(f"{source}: row {r + 1}: quaternion ({', '.join(cols)}) has norm {norm[r]:.6g}; expected a unit quaternion w, x, y, z (|‖q‖ − 1| ≤ {QUAT_TOL:g}); {int(bad.sum())} row(s) affected")
    return quat_to_matrix(torch.as_tensor(q / norm[:, None])).numpy()


def check_cycles(df: pd.DataFrame, source: str = "<cycles>") -> dict:
    """Validate a cycles table and return its arrays.

    Returns:
        ``{"P": (N, 3), "P_cmd": (N, 3) mm, "R", "R_cmd": (N, 3, 3) or None, "pose", "cycle",
        "command", "session": (N,) labels or None}``.
    Raises:
        DataError: a missing column, a NaN, a non-unit quaternion, orientation given for only
        the commanded or only the attained poses, a pose of one group with fewer than 2 cycles
        or a cycle listed twice.
    """
    need = ("pose", "cycle", *COMMAND_COLUMNS, *POSITION_COLUMNS)
    missing = [c for c in need if c not in df.columns]
    if missing:
        raise DataError(f"{source}: missing column(s) {', '.join(missing)}; expected pose, cycle, x_cmd, y_cmd, z_cmd, x, y, z (mm), optionally qw_cmd…qz_cmd with qw…qz, session, command; found {', '.join(map(str, df.columns))}")
    if len(df) == 0:
        raise DataError(f"{source}: no rows; expected one attained pose a row")
    has_q = [all(c in df.columns for c in cols) for cols in (QUAT_CMD_COLUMNS, QUAT_COLUMNS)]
    if has_q[0] != has_q[1]:
        given, lacking = (QUAT_CMD_COLUMNS, QUAT_COLUMNS) if has_q[0] else (QUAT_COLUMNS, QUAT_CMD_COLUMNS)
        raise DataError(f"{source}: orientation is given by {', '.join(given)} but {', '.join(lacking)} are missing; give both or neither")
    out = {
        "P_cmd": _numbers(df, COMMAND_COLUMNS, source),
        "P": _numbers(df, POSITION_COLUMNS, source),
        "R_cmd": _rotations(df, QUAT_CMD_COLUMNS, source) if has_q[0] else None,
        "R": _rotations(df, QUAT_COLUMNS, source) if has_q[0] else None,
    }
    for col in ("pose", "cycle", "command", "session"):
        if col in df.columns and df[col].isna().any():
            raise DataError(f"{source}: row {int(np.flatnonzero(df[col].isna().to_numpy())[0]) + 1}: column {col!r} is empty")
        out[col] = df[col].astype(str).to_numpy(dtype=object) if col in df.columns else None
    command = out["command"] if out["command"] is not None else np.full(len(df), "", dtype=object)
    keys = pd.DataFrame({"command": command, "pose": out["pose"], "cycle": out["cycle"]})
    dup = keys.duplicated()
    if dup.any():
        r = int(np.flatnonzero(dup.to_numpy())[0])
        raise DataError(f"{source}: row {r + 1}: pose {out['pose'][r]} cycle {out['cycle'][r]} is listed twice")
    counts = keys.groupby(["command", "pose"], sort=False).size()
    few = counts[counts < 2]
    if len(few):
        (cmd, pose), k = few.index[0], int(few.iloc[0])
        where = f" ({cmd} commands)" if cmd else ""
        raise DataError(f"{source}: pose {pose}{where} has {k} cycle; ISO 9283 needs at least 2 cycles of each pose (30 in the standard)")
    return out


# ----------------------------------------------------------------------------------------------
# The report


def iso9283_report(df: pd.DataFrame, frames=None, source: str = "<cycles>") -> dict:
    """AP and RP of every pose of a cycles table (see the module docstring for the columns).

    Args:
        df: the cycles table.
        frames: None (commanded and attained poses in one frame), or an object with
            ``to_base(P, R, session)`` (a :class:`~armcal.model.geometric.GeometricModel`) that
            maps the attained poses from the tracker frame into the robot base frame, in which
            the commanded poses are.
        source: named in error messages.
    Returns:
        ``{command: {pose: PoseCharacteristics}}`` in the order of first appearance; the one
        command is ``""`` without a ``command`` column. Each pose's commanded pose is the one of
        its first row.
    """
    c = check_cycles(df, source)
    P, R = c["P"], c["R"]
    if frames is not None:
        P, R = frames.to_base(P, R, c["session"])
    command = c["command"] if c["command"] is not None else np.full(len(P), "", dtype=object)
    out: dict = {}
    for cmd in dict.fromkeys(command.tolist()):
        poses = {}
        in_cmd = command == cmd
        for pose in dict.fromkeys(c["pose"][in_cmd].tolist()):
            rows = np.flatnonzero(in_cmd & (c["pose"] == pose))
            first = rows[0]
            spread = np.abs(c["P_cmd"][rows] - c["P_cmd"][first]).max()
            if spread > 1e-6:
                raise DataError(f"{source}: pose {pose} has different commanded positions in its rows (by {spread:.3g} mm); one commanded pose per name")
            orient = R is not None
            poses[pose] = pose_characteristics(
                c["P_cmd"][first], P[rows], c["R_cmd"][first] if orient else None, R[rows] if orient else None
            )
        out[cmd] = poses
    return out


def report_to_dict(report: dict) -> dict:
    """JSON-safe form: ``{"poses": {pose: {...}}}`` for one unnamed command group, else
    ``{"commands": {command: {"poses": {pose: {...}}}}}``."""
    groups = {cmd: {"poses": {p: r.to_dict() for p, r in poses.items()}} for cmd, poses in report.items()}
    if list(groups) == [""]:
        return groups[""]
    return {"commands": groups}


_COLUMNS = ("AP_P", "AP_x", "AP_y", "AP_z", "RP_l", "AP_a", "AP_b", "AP_c", "RP_a", "RP_b", "RP_c")


def format_report(report: dict) -> str:
    """A plain-text table per command group (mm for AP_P…RP_l, deg for the angles; ``-`` where
    there is no orientation)."""
    lines = []
    for cmd, poses in report.items():
        if cmd:
            lines.append(f"{cmd} commands")
        width = max(4, *(len(p) for p in poses))
        lines.append(f"{'pose':<{width}} {'n':>4} " + " ".join(f"{c:>9}" for c in _COLUMNS) + "   (mm; angles deg)")
        for p, r in poses.items():
            vals = [getattr(r, k) for k in _COLUMNS]
            lines.append(f"{p:<{width}} {r.n:>4} " + " ".join(f"{'-':>9}" if v is None else f"{v:>9.4f}" for v in vals))
        lines.append("")
    return "\n".join(lines).rstrip("\n")


# ----------------------------------------------------------------------------------------------
# The cube test on a virtual arm


def cube_poses(centre_mm, edge_mm: float) -> tuple[list[str], np.ndarray]:
    """The five test positions of ISO 9283 §6.2 in a cube (mm).

    The measuring plane is the cube's diagonal plane through its vertical edges at
    ``(−h, −h)`` and ``(+h, +h)`` (h = edge / 2, relative to the centre): a rectangle of
    edge × edge·√2 whose diagonal is edge·√3. P1 is the centre; P2–P5 lie on the plane's
    diagonals at 10 % of that diagonal from the corners (``centre + 0.8 · (corner − centre)``),
    going round the plane: P2 near ``(−h, −h, +h)``, P3 ``(+h, +h, +h)``, P4 ``(+h, +h, −h)``,
    P5 ``(−h, −h, −h)``.

    Returns:
        ``(names, P)``: ``["P1", …, "P5"]`` and (5, 3) positions (mm).
    """
    c = np.asarray(centre_mm, dtype=np.float64)
    h = 0.5 * float(edge_mm)
    corners = h * np.array([[-1.0, -1.0, 1.0], [1.0, 1.0, 1.0], [1.0, 1.0, -1.0], [-1.0, -1.0, -1.0]])
    k = 1.0 - 2.0 * PLANE_CORNER_FRACTION  # corner→centre is half the diagonal
    return [f"P{i}" for i in range(1, 6)], np.vstack([c, c + k * corners])


def truth_frames(truth):
    """The virtual arm's true frames as a :class:`~armcal.model.geometric.GeometricModel` (its
    ``to_base`` is a perfect tracker registration)."""
    from armcal.model.geometric import GeometricModel

    return GeometricModel(truth.robot, dict(truth.bases), dict(truth.tools))


def _nominal_robot(truth):
    """The truth's nominal robot: kept in the truth file, else (older files) the built-in robot of that name."""
    from armcal.model.robot import load_robot

    if truth.nominal_robot is not None:
        return truth.nominal_robot
    try:
        return load_robot(truth.nominal)
    except ArmcalError:
        raise ArmcalError(f"the truth's nominal robot {truth.nominal!r} is not a built-in robot and this truth file predates keeping "
                          "it; the cube test needs its nominal kinematics: run armcal simulate again to rewrite the truth file") from None


def _play_cycles(truth, q: np.ndarray, cycles: int, session: str, target: str, rng: np.random.Generator, sigma_deg: float, noise: bool):
    """(cycles · 5) measured poses: each cycle plays the five joint vectors in order, each with
    its own random joint error N(0, sigma_deg) (the arm's repeatability), plus tracker noise."""
    from armcal.simulate import play

    q_run = np.tile(q, (cycles, 1))
    jitter = np.radians(sigma_deg) * rng.standard_normal(q_run.shape)
    noise_seed = int(rng.integers(0, 2**31 - 1))
    return play(truth, q_run + (jitter if noise else 0.0), session=session, target=target, seed=noise_seed, noise=noise)


def _rows(command: str, names, P_cmd, R_cmd, q, meas, cycles: int, session: str) -> pd.DataFrame:
    k = len(names)
    cols = {
        "command": np.full(k * cycles, command, dtype=object),
        "pose": np.tile(np.asarray(names, dtype=object), cycles),
        "cycle": np.repeat(np.arange(1, cycles + 1), k),
        "session": np.full(k * cycles, session, dtype=object),
    }
    cols.update({c: np.tile(P_cmd[:, i], cycles) for i, c in enumerate(COMMAND_COLUMNS)})
    quat_cmd = matrix_to_quat(torch.as_tensor(R_cmd)).numpy()
    if meas.rotation is not None:
        cols.update({c: np.tile(quat_cmd[:, i], cycles) for i, c in enumerate(QUAT_CMD_COLUMNS)})
    cols.update({c: meas.position[:, i] for i, c in enumerate(POSITION_COLUMNS)})
    if meas.rotation is not None:
        quat = matrix_to_quat(torch.as_tensor(meas.rotation)).numpy()
        cols.update({c: quat[:, i] for i, c in enumerate(QUAT_COLUMNS)})
    cols.update({f"q{j + 1}": np.tile(np.degrees(q[:, j]), cycles) for j in range(q.shape[1])})
    return pd.DataFrame(cols)


def _cube_joints(nominal, T_cmd: np.ndarray, tool: np.ndarray, seed: int, names, where: str) -> np.ndarray:
    """(5, 6) nominal-IK joints (rad) of the cube poses, on one configuration branch where it can:
    P1 from the zero joints (else the nearest poses of the IK's seed table), P2–P5 from P1's
    joints, and a pose not reached from there from the seed table."""
    from armcal.compensate import nominal_ik

    q, ok = np.full((len(T_cmd), nominal.n_joints), np.nan), np.zeros(len(T_cmd), dtype=bool)
    first = nominal_ik(nominal, T_cmd[:1], tool=tool, seeds=np.zeros((1, nominal.n_joints)))
    if first.ok.all():
        ik = nominal_ik(nominal, T_cmd, q0=first.q[0], tool=tool)
        q[ik.ok], ok = ik.q[ik.ok], ik.ok.copy()
    if not ok.all():
        rest = np.flatnonzero(~ok)
        ik = nominal_ik(nominal, T_cmd[rest], tool=tool, seed=seed)
        q[rest[ik.ok]], ok[rest[ik.ok]] = ik.q[ik.ok], True
    if not ok.all():
        bad = [names[i] for i in np.flatnonzero(~ok)]
        raise ArmcalError(f"the nominal inverse kinematics reaches no joints within the limits for {', '.join(bad)} ({where}); choose a smaller cube or another centre")
    return q


def cube_test(truth, model=None, *, cycles: int = 30, seed: int = 0, edge_mm: float | None = None, centre_mm=None,
              rpy_deg_cmd=None, joint_sigma_deg: float = JOINT_REPEATABILITY_DEG, noise: bool = True) -> pd.DataFrame:
    """The ISO 9283 cube test played on a virtual arm: a cycles table for :func:`iso9283_report`.

    The controller commands P1…P5 (:func:`cube_poses`) with one orientation, in its robot base
    frame, with the tool it knows: the calibration's base and tool frames when ``model`` is
    given, else the truth's own (a perfectly registered controller). The ``nominal`` rows play
    the nominal robot's inverse kinematics (:func:`armcal.compensate.nominal_ik`); with a model,
    ``compensated`` rows play :func:`armcal.compensate.compensate_poses` of the same poses
    (mapped into the tracker frame with the model's base, started from the nominal joints).
    Each cycle visits P1→P5 in order; every visit adds a random joint error
    N(0, ``joint_sigma_deg``) per joint (the arm's repeatability) and the truth's tracker noise.

    Args:
        truth: the virtual arm (:class:`armcal.simulate.Truth`); its first session and target.
        model: None, a fitted :class:`~armcal.calibrator.Calibrator` or a model directory.
        cycles: cycles of the five poses (30 in the standard).
        seed: seeds the joint errors and the tracker noise.
        edge_mm: cube edge; default 0.32 × the nominal reach bound (400 mm for the TX2-90L).
        centre_mm: (3,) cube centre in the robot base frame; default 0.48 × the reach in front of
            the base (+x) at the height of the shoulder (``d1``): (600, 0, 0) mm for the TX2-90L.
            Where a default cube's five poses are not all reached by the nominal IK (an arm with
            a tall shoulder or offset links, whose reach bound is loose), the default is the
            largest edge of 0.28, 0.24 … 0.12 × the reach bound that fits at a centre of 0.48,
            0.42, 0.54, 0.36 or 0.30 × it (the first that fits, in that order).
        rpy_deg_cmd: commanded fixed-axis roll, pitch, yaw (deg) of the target, the same at all
            poses; default ``Rx(180°) · R_tool``: the flange's z axis points down (−z of the
            base), whatever the tool's orientation (``R_tool`` of the controller's tool).
        joint_sigma_deg: the arm's per-joint repeatability σ (deg).
        noise: False plays every visit noise-free (no joint error, no tracker noise).
    Returns:
        Columns ``command, pose, cycle, session``, commanded ``x_cmd… qz_cmd`` in the robot base
        frame, attained ``x… qz`` in the **tracker frame** (as measured; orientation columns only
        when the truth measures orientation) and the commanded joints ``q1…q6`` (deg). Evaluate
        with ``iso9283_report(df, frames)`` and the frames the commands used:
        ``load(model).geometric_`` or :func:`truth_frames`.
    """
    from armcal.compensate import compensate_poses, reach_bound

    if isinstance(cycles, bool) or not isinstance(cycles, (int, np.integer)) or cycles < 2:
        raise ArmcalError(f"cycles must be an integer of at least 2, found {cycles!r}")
    nominal = _nominal_robot(truth)
    session, target = truth.sessions[0], truth.targets[0]
    cal = None if model is None else _calibrator(model)
    if cal is None:
        geo = truth_frames(truth)
    else:
        geo = cal.geometric_
    tool = geo.tools[geo.resolve_targets(target, 1)[0]]
    reach = float(reach_bound(nominal.dh_table()))
    if rpy_deg_cmd is None:
        R_one = np.diag([1.0, -1.0, -1.0]) @ tool[:3, :3]  # Rx(180°): the flange points down
    else:
        R_one = rpy_to_matrix(torch.as_tensor(np.radians(rpy_deg_cmd), dtype=torch.float64)).numpy()
    height = float(nominal.dh_table()[0, 2])
    edges = [e * reach for e in _CUBE_EDGES_OF_REACH] if edge_mm is None else [float(edge_mm)]
    centres = [np.array([c * reach, 0.0, height]) for c in _CUBE_CENTRES_OF_REACH] if centre_mm is None else [np.asarray(centre_mm, dtype=np.float64)]
    failure = None
    for edge, centre in ((e, c) for e in edges for c in centres):  # the largest edge first, each at every centre
        names, P_cmd = cube_poses(centre, edge)
        R_cmd = np.repeat(R_one[None], len(names), axis=0)
        T_cmd = np.tile(np.eye(4), (len(names), 1, 1))
        T_cmd[:, :3, :3], T_cmd[:, :3, 3] = R_cmd, P_cmd
        try:
            q_nom = _cube_joints(nominal, T_cmd, tool, seed, names, f"cube edge {edge:.0f} mm at {np.round(centre, 1).tolist()} mm")
            break
        except ArmcalError as exc:
            failure = exc
    else:
        if len(edges) * len(centres) == 1:
            raise failure
        raise ArmcalError(f"no cube fits the arm (edges {min(edges):.0f}–{max(edges):.0f} mm, centres {min(c[0] for c in centres):.0f}–"
                          f"{max(c[0] for c in centres):.0f} mm in front of the base, at z = {centres[0][2]:.0f} mm): give the cube's edge and centre")
    rng = np.random.default_rng([int(seed), 9283])
    meas = _play_cycles(truth, q_nom, cycles, session, target, rng, joint_sigma_deg, noise)
    parts = [_rows("nominal", names, P_cmd, R_cmd, q_nom, meas, cycles, session)]
    if cal is not None:
        P_t, R_t = geo.to_tracker(P_cmd, R_cmd, session)
        from armcal.data import Targets

        res = compensate_poses(cal, Targets(position=P_t, rotation=R_t if cal.orientation_ else None, q=q_nom,
                                            session=np.full(len(names), session), target=np.full(len(names), target)))
        if not res.ok.all():
            i = int(np.flatnonzero(~res.ok)[0])
            raise ArmcalError(f"compensation refused {names[i]} ({res.status[i]}: {res.reason[i]}); choose a smaller cube or another centre")
        meas_c = _play_cycles(truth, res.q, cycles, session, target, rng, joint_sigma_deg, noise)
        parts.append(_rows("compensated", names, P_cmd, R_cmd, res.q, meas_c, cycles, session))
    return pd.concat(parts, ignore_index=True)


def _calibrator(model):
    from armcal.calibrator import Calibrator, load

    return model if isinstance(model, Calibrator) else load(model)
