"""The ISO 9283 cube test played on a virtual arm (:class:`armcal.simulate.Truth`): the program of
:func:`~armcal.iso9283.program.cube_program` (one configuration throughout), nominal and,
given a calibration, compensated commands, each visit with the arm's repeatability and the
tracker's noise; and the compensated joints of a program (:func:`compensated_joints`), which the
``armcal iso9283 program --model`` command writes for a real arm.

Units: mm, rad inside; tables in deg, mm, quaternions w, x, y, z.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import torch

from armcal.errors import ArmcalError
from armcal.geometry.rotations import matrix_to_quat
from armcal.iso9283.evaluation import COMMAND_COLUMNS, POSITION_COLUMNS, QUAT_CMD_COLUMNS, QUAT_COLUMNS
from armcal.iso9283.program import CubeProgram, CubeSettings, cube_program

__all__ = ["JOINT_REPEATABILITY_DEG", "truth_frames", "compensated_joints", "cube_test"]

JOINT_REPEATABILITY_DEG = 5e-4
"""σ (deg) of the random joint error of each cycle on the virtual arm: about 0.005 mm per axis at
the tool of a metre-sized arm, so that with the tracker noise RP_l lands near the ±0.03–0.06 mm
datasheet repeatability of arms of the TX2-90 class."""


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


def compensated_joints(cal, program: CubeProgram, session=None, target=None) -> np.ndarray:
    """(5, 6) rad: the calibrated model's joints for the program's poses (commanded in the model's
    robot base frame), started from the nominal joints, so they keep the program's configuration
    (:func:`armcal.compensate.compensate_poses`, frame ``base``). ArmcalError naming the pose
    compensation refuses."""
    from armcal.compensate import compensate_poses
    from armcal.data import Targets

    n = len(program.names)
    R = np.repeat(program.R[None], n, axis=0)
    labels = {} if session is None else {"session": np.full(n, session)}
    res = compensate_poses(cal, Targets(position=program.P, rotation=R if cal.orientation_ else None, q=program.q, target=None if target is None else np.full(n, target), **labels),
                           frame="base")
    if not res.ok.all():
        i = int(np.flatnonzero(~res.ok)[0])
        raise ArmcalError(f"compensation refused {program.names[i]} ({res.status[i]}: {res.reason[i]}); choose a smaller cube or another centre")
    return res.q


def _play_cycles(truth, q: np.ndarray, cycles: int, session: str, target: str, rng: np.random.Generator, sigma_deg: float, noise: bool):
    """(cycles · 5) measured poses: each cycle plays the five joint vectors in order, each with
    its own random joint error N(0, sigma_deg) (the arm's repeatability), plus tracker noise."""
    from armcal.simulate import play

    q_run = np.tile(q, (cycles, 1))
    jitter = np.radians(sigma_deg) * rng.standard_normal(q_run.shape)
    noise_seed = int(rng.integers(0, 2**31 - 1))
    return play(truth, q_run + (jitter if noise else 0.0), session=session, target=target, seed=noise_seed, noise=noise)


def _rows(command: str, program: CubeProgram, q, meas, session: str) -> pd.DataFrame:
    names, cycles = program.names, program.settings.cycles
    k = len(names)
    cols = {
        "command": np.full(k * cycles, command, dtype=object),
        "pose": np.tile(np.asarray(names, dtype=object), cycles),
        "cycle": np.repeat(np.arange(1, cycles + 1), k),
        "session": np.full(k * cycles, session, dtype=object),
    }
    cols.update({c: np.tile(program.P[:, i], cycles) for i, c in enumerate(COMMAND_COLUMNS)})
    quat_cmd = matrix_to_quat(torch.as_tensor(program.R)).numpy()
    if meas.rotation is not None:
        cols.update({c: np.full(k * cycles, quat_cmd[i]) for i, c in enumerate(QUAT_CMD_COLUMNS)})
    cols.update({c: meas.position[:, i] for i, c in enumerate(POSITION_COLUMNS)})
    if meas.rotation is not None:
        quat = matrix_to_quat(torch.as_tensor(meas.rotation)).numpy()
        cols.update({c: quat[:, i] for i, c in enumerate(QUAT_COLUMNS)})
    cols.update({f"q{j + 1}": np.tile(np.degrees(q[:, j]), cycles) for j in range(q.shape[1])})
    return pd.DataFrame(cols)


def cube_test(truth, model=None, *, cycles: int = 30, seed: int = 0, edge_mm: float | None = None, centre_mm=None,
              rpy_deg_cmd=None, joint_sigma_deg: float = JOINT_REPEATABILITY_DEG, noise: bool = True, settings: CubeSettings | dict | None = None) -> pd.DataFrame:
    """The ISO 9283 cube test played on a virtual arm: a cycles table for :func:`iso9283_report`.

    The controller commands P1…P5 of :func:`~armcal.iso9283.program.cube_program` (the largest
    cube its nominal kinematics reach in one configuration, or the given one) with one
    orientation, in its robot base frame, with the tool it knows: the calibration's base and
    tool frames when ``model`` is given, else the truth's own (a perfectly registered
    controller). The ``nominal`` rows play the program's nominal joints; with a model,
    ``compensated`` rows play :func:`compensated_joints`. Each cycle visits P1→P5 in order;
    every visit adds a random joint error N(0, ``joint_sigma_deg``) per joint (the arm's
    repeatability) and the truth's tracker noise.

    Args:
        truth: the virtual arm (:class:`armcal.simulate.Truth`); its first session and target.
        model: None, a fitted :class:`~armcal.calibrator.Calibrator` or a model directory.
        cycles, edge_mm, centre_mm, rpy_deg_cmd: :class:`CubeSettings` ``cycles``, ``edge_mm``,
            ``centre_mm``, ``rpy_deg`` (the settings' others in ``settings``).
        seed: seeds the joint errors and the tracker noise.
        joint_sigma_deg: the arm's per-joint repeatability σ (deg).
        noise: False plays every visit noise-free (no joint error, no tracker noise).
    Returns:
        Columns ``command, pose, cycle, session``, commanded ``x_cmd… qz_cmd`` in the robot base
        frame, attained ``x… qz`` in the **tracker frame** (as measured; orientation columns only
        when the truth measures orientation) and the commanded joints ``q1…q6`` (deg). Evaluate
        with ``iso9283_report(df, frames)`` and the frames the commands used:
        ``load(model).geometric_`` or :func:`truth_frames`.
    """
    s = dict(settings.to_dict() if isinstance(settings, CubeSettings) else settings or {})
    s |= {"cycles": cycles, "edge_mm": edge_mm, "centre_mm": None if centre_mm is None else tuple(float(v) for v in centre_mm),
          "rpy_deg": None if rpy_deg_cmd is None else tuple(float(v) for v in rpy_deg_cmd)}
    nominal = _nominal_robot(truth)
    session, target = truth.sessions[0], truth.targets[0]
    cal = None if model is None else _calibrator(model)
    geo = truth_frames(truth) if cal is None else cal.geometric_
    tool = geo.tools[geo.resolve_targets(target, 1)[0]]
    program = cube_program(nominal, tool=tool, settings=s)
    rng = np.random.default_rng([int(seed), 9283])
    meas = _play_cycles(truth, program.q, program.settings.cycles, session, target, rng, joint_sigma_deg, noise)
    parts = [_rows("nominal", program, program.q, meas, session)]
    if cal is not None:
        q_c = compensated_joints(cal, program, session, target)
        meas_c = _play_cycles(truth, q_c, program.settings.cycles, session, target, rng, joint_sigma_deg, noise)
        parts.append(_rows("compensated", program, q_c, meas_c, session))
    return pd.concat(parts, ignore_index=True)


def _calibrator(model):
    from armcal.calibrator import Calibrator, load

    return model if isinstance(model, Calibrator) else load(model)
