"""The public calls of compensation — :func:`compensate_poses`, :func:`compensate_program`,
:func:`intended_poses` — and the pipeline they share (:func:`run`): targets in, a
:class:`~armcal.compensate.result.CompensationResult` out.
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import torch

from armcal._threads import limit_threads
from armcal.calibrator import Calibrator, load
from armcal.compensate import stages
from armcal.compensate.model_solve import pos_r95
from armcal.compensate.request import Progress, Request
from armcal.compensate.result import CompensationResult
from armcal.compensate.settings import CompensationSettings, Status, resolve_settings
from armcal.data.checks import DataWarning
from armcal.data.measurements import DEFAULT_SESSION, DEFAULT_TARGET
from armcal.errors import ArmcalError, DataError
from armcal.geometry.kinematics import FEW_ROWS, forward_kinematics
from armcal.model.configuration import configuration_family, configuration_names, parse_configuration
from armcal.model.robot import Frame

__all__ = ["FRAMES", "compensate_poses", "compensate_program", "intended_poses", "work_object_matrix", "run"]

_THREADS = 1  # torch threads of a compensation: its operations are small (docs/performance-notes.md)


def _calibrator(cal) -> Calibrator:
    """A fitted calibrator with a physical skeleton: ``cal`` itself, or the model directory ``cal`` loaded."""
    c = cal.check_fitted() if isinstance(cal, Calibrator) else load(cal)
    if c.method == "dnn":
        raise ArmcalError("a dnn model has no physical skeleton (no base or tool frame) to express a target in; compensate with a hybrid, coupled, lm or frames model")
    return c


def _row_labels(value, default, n: int, what: str) -> np.ndarray:
    """(n,) object array of text labels from one label or one per row (``value``, else
    ``default``, else armcal's default label for ``what``, "session" or "target")."""
    if value is None:
        value = default
    if value is None:
        value = DEFAULT_SESSION if what == "session" else DEFAULT_TARGET
    arr = np.asarray(value).astype(str).astype(object)
    if arr.ndim == 0:
        return np.full(n, str(arr), dtype=object)
    if arr.shape != (n,):
        raise DataError(f"{what} labels: expected one label or {n}, found shape {arr.shape}")
    return arr


def _requested_flags(configuration, family, n: int) -> np.ndarray:
    """(n, 3) int8 requested flags (0 = free) from one configuration text or one per row."""
    if configuration is None:
        return np.zeros((n, 3), dtype=np.int8)
    arr = np.asarray(configuration, dtype=object)
    if arr.ndim == 0:
        return np.broadcast_to(parse_configuration(arr.item(), family), (n, 3)).copy()
    if arr.shape != (n,):
        raise DataError(f"configuration: expected one configuration or {n}, found shape {arr.shape}")
    cache: dict = {}
    return np.stack([cache.setdefault(t, parse_configuration(t, family)) for t in arr.tolist()]) if n else np.zeros((0, 3), dtype=np.int8)


def run(request: Request, q_start: np.ndarray, t0: float) -> CompensationResult:
    """The pipeline: the stages of :mod:`armcal.compensate.stages` in order on ``request`` from
    the start joints ``q_start`` (N, 6) rad (NaN rows: none), timed from ``t0``
    (``time.perf_counter()``)."""
    progress = Progress(q_start)
    far = stages.refuse_out_of_reach(request, progress)
    stages.start_from_ik(request, progress, far)
    rows = progress.verdicts.pending()
    stages.first_solve(request, progress, rows)
    if rows.size:
        stages.retry_from_ik(request, progress, rows)
        stages.retry_other_configurations(request, progress, rows)
        stages.continue_solves(request, progress, rows)
        progress.give_back()
    return _result(request, progress, far, t0)


def _result(request: Request, progress: Progress, far: np.ndarray, t0: float) -> CompensationResult:
    """The result of a finished pipeline."""
    sol, verdicts, family, n, s = progress.solved, progress.verdicts, request.family, request.n, request.settings
    source = np.full(n, "target" if request.orientation else "none", dtype=object)
    if not request.orientation:  # position only: minimum-norm steps from the start keep its orientation but for what the position needs
        source[request.given] = "start"
        source[progress.filled] = "nominal_ik"
    source[progress.lost] = "target" if request.orientation else "none"
    shown = np.isfinite(sol.q).all(axis=1)
    config = np.full(n, "", dtype=object)
    if family is not None and shown.any():
        config[shown] = configuration_names(sol.flags(np.flatnonzero(shown), request.robot, family), family)
    ok = verdicts.status == Status.OK.value
    info = {"jacobian": s.jacobian, "rows_with_model_jacobian": int(np.count_nonzero(sol.exact)), "tol_mm": s.tol_mm, "tol_deg": s.tol_deg,
            "max_joint_change_deg": s.max_joint_change_deg, "configuration_family": family, "rows_beyond_reach": int(np.count_nonzero(far))}
    if request.posture is not None:  # an arm with joints to spare: which posture its solutions keep (six-axis info stays as it was)
        info["posture"] = request.rule
    if request.held is not None:
        info["held_joints"] = [int(k) + 1 for k in np.flatnonzero(request.held)]
    return CompensationResult(
        q=sol.q,
        q_start=progress.q_start,
        status=verdicts.status,
        reason=verdicts.reason,
        residual_mm=sol.e_mm,
        residual_deg=sol.e_deg,
        iterations=sol.iterations,
        desired_base=request.T_des,
        session=np.asarray(request.session, dtype=object),
        target=np.asarray(request.target, dtype=object),
        configuration=config,
        orientation_source=source,
        pos_r95_mm=pos_r95(request.cal, sol.q, request.target, ok) if s.uncertainty else None,
        seconds=time.perf_counter() - t0,
        info=info,
    )


def _compensate(cal, P_des, R_des, q_start, labels: tuple, s: CompensationSettings, t0: float, *, requested=None, home=None,
                start_name: str = "the start joints") -> CompensationResult:
    """:func:`run` on desired poses in the base frame (P_des (N, 3) mm, R_des (N, 3, 3) or None),
    start joints (N, 6) rad or None, ``labels`` ``(session, target)``, on _THREADS torch threads
    (the calibrator's own calls too: :meth:`Calibrator.inference`) and, for more than FEW_ROWS
    targets, as many BLAS threads (below that, setting the limit costs more than it saves)."""
    with limit_threads(_THREADS, blas=len(P_des) > FEW_ROWS), cal.inference(_THREADS):
        request, q0 = Request.of(cal, P_des, R_des, q_start, labels, s, requested=requested, home=home, start_name=start_name)
        return run(request, q0, t0)


def _target_arrays(targets, n_joints: int = 6) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Positions (N, 3) mm, rotations (N, 3, 3) or None and start joints (N, 6) rad or None of
    :class:`armcal.data.Targets`, checked."""
    P = np.asarray(targets.position, dtype=np.float64)
    n = len(P)
    if P.ndim != 2 or P.shape[1] != 3:
        raise DataError(f"targets: expected (N, 3) positions in mm, found shape {P.shape}")
    R = None if targets.rotation is None else np.asarray(targets.rotation, dtype=np.float64)
    if R is not None and R.shape != (n, 3, 3):
        raise DataError(f"targets: expected ({n}, 3, 3) rotations, found shape {R.shape}")
    q = None if targets.q is None else np.asarray(targets.q, dtype=np.float64)
    if q is not None and q.shape != (n, n_joints):
        raise DataError(f"targets: expected ({n}, {n_joints}) start joints (one column per joint of the robot; rad, mm for a prismatic joint), found shape {q.shape}")
    return P, R, q


FRAMES = ("base", "tracker", "work")


def work_object_matrix(spec) -> np.ndarray:
    """(4, 4) ``T_base_work`` (mm) of a work object: a (4, 4) pose, six numbers
    ``x, y, z, rx, ry, rz`` (mm, deg; fixed-axis roll-pitch-yaw as the ``[tool]`` / ``[base]``
    frames of a robot file), their text ``"x,y,z,rx,ry,rz"``, or a TOML file with ``xyz`` and
    ``rpy`` (top level or in a ``[work_object]`` table)."""
    import tomllib
    from pathlib import Path

    if isinstance(spec, (str, Path)) and Path(str(spec)).suffix == ".toml":
        path = Path(str(spec))
        try:
            doc = tomllib.loads(path.read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise DataError(f"{path}: cannot read the work-object file ({exc})") from None
        doc = doc.get("work_object", doc)
        if set(doc) != {"xyz", "rpy"}:
            raise DataError(f"{path}: expected xyz = [x, y, z] (mm) and rpy = [rx, ry, rz] (deg), found keys {', '.join(sorted(doc)) or 'none'}")
        spec = list(doc["xyz"]) + list(doc["rpy"])
    if isinstance(spec, str):
        try:
            spec = [float(v) for v in spec.replace(";", ",").split(",")]
        except ValueError:
            raise DataError(f"work object: expected x,y,z,rx,ry,rz (mm, deg) or a .toml file, found {spec!r}") from None
    arr = np.asarray(spec, dtype=np.float64)
    if arr.shape == (4, 4):
        return arr
    if arr.shape != (6,) or not np.all(np.isfinite(arr)):
        raise DataError(f"work object: expected six numbers x,y,z,rx,ry,rz (mm, deg) or a (4, 4) pose, found shape {arr.shape}")
    return Frame(tuple(arr[:3]), tuple(arr[3:])).matrix()


def _frame_poses(cal, P, R, labels, session, frame: str, work_object) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Positions (N, 3) mm and rotations of the targets mapped into the base frame, and the session
    label of every row, for targets given in ``frame``."""
    geo, n = cal.geometric_, len(P)
    if frame not in FRAMES:
        raise ArmcalError(f"frame: expected one of {', '.join(FRAMES)}, found {frame!r}")
    if (work_object is not None) != (frame == "work"):
        raise ArmcalError("a work object (work_object=, --work-object) goes with frame 'work', and frame 'work' needs one")
    if frame == "base":
        return P, R, labels
    if frame == "work":
        W = work_object_matrix(work_object)
        return P @ W[:3, :3].T + W[:3, 3], None if R is None else W[:3, :3] @ R, labels
    if session is None and len(geo.bases) > 1 and set(labels.tolist()) - set(geo.bases):
        raise ArmcalError(
            f"the model has several tracker sessions ({', '.join(geo.bases)}) and the targets name none of them: "
            "say which frame the targets are in (a session column, session=, or armcal compensate --session S)"
        )
    sess = geo.resolve_sessions(labels, n)
    P_base, R_base = geo.to_base(P, R, sess)
    return P_base, R_base, sess


def compensate_poses(cal, targets, *, session=None, frame="tracker", work_object=None, configuration=None, home=None, settings=None, **options) -> CompensationResult:
    """Joints at which the calibrated model predicts each desired pose of the measured target.

    Args:
        cal: a fitted :class:`armcal.calibrator.Calibrator` or a model directory.
        targets: :class:`armcal.data.Targets`: desired positions (mm) and optional rotations in
            ``frame``, optional start joints ``q`` (rad; they fix the configuration; rows without
            them, or with NaN, start from the geometric IK of the model's skeleton in the requested
            configuration nearest to ``home``), ``session``, ``target`` and ``configuration`` labels.
        session: one session label for every row (overrides ``targets.session``); with the
            tracker frame its base frame maps the targets into the robot base frame.
        frame: the frame the targets are in: ``"tracker"`` (default here, the frame of the
            calibration data and of :meth:`Calibrator.predict`), ``"base"`` (the robot base frame
            of the model, frame 0 of its chain: what a robot program uses; the default of
            ``armcal compensate``) or ``"work"`` (a work object given by ``work_object``).
        work_object: with ``frame="work"``, ``T_base_work``: see :func:`work_object_matrix`.
        configuration: the arm configuration wanted (one text or one per row, e.g.
            ``"righty,epositive,wpositive"``, a subset leaves flags free; overrides
            ``targets.configuration``); see :mod:`armcal.model.configuration`. Rows with start
            joints and none requested keep the start's. A solution in another configuration is
            refused (``configuration_change``).
        home: (n,) joints (rad) the IK solution is chosen nearest to; default the robot file's
            ``home`` (zeros without one). An arm with joints to spare takes the solution nearest
            to the start joints, else to home (``info["posture"]`` says which).
        settings: a :class:`CompensationSettings` (or a dict of them); default the defaults.
        **options: single settings by name (``max_iterations=``, ``tol_mm=``, ``tol_deg=``,
            ``max_joint_change_deg=``, ``jacobian=``, ``orientation_weight=``, ``chunk_size=``,
            ``unreachable_mm=``, ``unreachable_deg=``, ``ik_seeds=``, ``seed=``,
            ``hold_joints=``), overriding
            ``settings``; see :class:`CompensationSettings`. Unknown names raise ArmcalError.
    Returns:
        :class:`CompensationResult`.
    """
    t0 = time.perf_counter()
    s = resolve_settings(settings, options)
    cal = _calibrator(cal)
    P, R, q = _target_arrays(targets, cal.geometric_.robot.n_joints)
    n = len(P)
    geo = cal.geometric_
    if R is not None and getattr(cal, "orientation_", True) is False:
        warnings.warn(DataWarning(
            f"the {n} targets carry orientations, but the model is position-only (its tool orientation was never identified): "
            "their orientations are reached through the robot file's tool rotation, not a calibrated one; "
            "targets without orientation columns keep each start's orientation instead"), stacklevel=2)
    labels = _row_labels(session, targets.session, n, "session")
    P_base, R_base, sess = _frame_poses(cal, P, R, labels, session, frame, work_object)
    tgt = geo.resolve_targets(_row_labels(None, targets.target, n, "target"), n)
    wanted = configuration if configuration is not None else getattr(targets, "configuration", None)
    requested = _requested_flags(wanted, configuration_family(geo.robot), n)
    return _compensate(cal, P_base, R_base, q, (sess, tgt), s, t0, requested=requested, home=home)


def intended_poses(cal, q_program, *, nominal_robot=None, target=None) -> np.ndarray:
    """(N, 4, 4) ``T_base_target`` the nominal controller intends for ``q_program`` (N, 6) rad:
    the nominal DH chain in the model's base frame with the model's identified tool of ``target``."""
    cal = _calibrator(cal)
    nominal = cal.nominal_robot(nominal_robot)
    q = np.asarray(q_program, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != nominal.n_joints:
        raise DataError(f"joint program: expected an (N, {nominal.n_joints}) array of joint angles in rad, found shape {q.shape}")
    tgt = cal.geometric_.resolve_targets(_row_labels(target, next(iter(cal.geometric_.tools)), len(q), "target"), len(q))
    tools = cal.geometric_.tool_matrices(tgt, len(q))
    return forward_kinematics(torch.as_tensor(q), nominal.dh_table(), nominal.convention, tool=tools, prismatic=nominal.prismatic).numpy()


def compensate_program(cal, q_program, *, nominal_robot=None, target=None, session=None, configuration=None, settings=None, **options) -> CompensationResult:
    """Joints that make the real arm reach what the nominal controller intends for a program.

    The intent of each row is :func:`intended_poses` — the nominal kinematics of the robot file in
    the model's base frame with the model's identified tool — so the correction is exactly the
    kinematic and non-geometric error the calibration identified (frames are not "corrected":
    the base and tool are the ones the model uses). The solve starts from the program's joints.

    Args:
        cal: a fitted :class:`~armcal.calibrator.Calibrator` or a model directory.
        q_program: (N, 6) program joints (rad) as the controller would run them.
        nominal_robot: the controller's robot (Robot, built-in name or file); default the
            built-in robot the model was calibrated from.
        target: the tool (one label or one per row; default the model's first target).
        session: labels written with the result (the base frame plays no part in the intent).
        configuration: the configuration to keep (one text or one per row); default each program
            row's own (a row whose program joints are in another is refused).
        settings, **options: solver settings as for :func:`compensate_poses` (``ik_seeds`` and
            ``seed`` play no part: every row starts from its program joints).
    Returns:
        :class:`CompensationResult` (``desired_base`` holds the intent).
    """
    t0 = time.perf_counter()
    s = resolve_settings(settings, options)
    cal = _calibrator(cal)
    geo = cal.geometric_
    T = intended_poses(cal, q_program, nominal_robot=nominal_robot, target=target)
    n = len(T)
    q = np.asarray(q_program, dtype=np.float64)
    if not np.all(np.isfinite(q)):
        raise DataError("joint program: found non-finite joint angles; remove or fix those rows")
    tgt = geo.resolve_targets(_row_labels(target, next(iter(geo.tools)), n, "target"), n)
    sess = geo.resolve_sessions(_row_labels(session, next(iter(geo.bases)), n, "session"), n)
    requested = _requested_flags(configuration, configuration_family(geo.robot), n)
    return _compensate(cal, T[:, :3, 3].copy(), T[:, :3, :3].copy(), q, (sess, tgt), s, t0, requested=requested, start_name="the program's joints")
