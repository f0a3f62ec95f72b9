"""A measured cube test back from a real arm: the program file read and checked, and a campaign
in the ordinary measurement format paired with it into the cycles table the evaluation reads.

The arm runs the program (:func:`~armcal.iso9283.program.program_table`, written by ``armcal
iso9283 program``); the tracker measures every visit; the campaign comes back as ordinary
measurements (``q1…q6`` deg, ``x, y, z`` mm and ``qw…qz`` in the tracker frame, ``session``; e.g.
through ``armcal import``). Each measured row is paired with its program row:

* by its ``pose`` and ``cycle`` columns (and ``command``, default ``nominal``) where the file has
  them (e.g. the program was the joint log of the import), its joints then checked against the
  program's within :data:`JOINT_MATCH_DEG`;
* else by its joints: the program's (command, pose) whose joints all lie within
  :data:`JOINT_MATCH_DEG` of the row's (the five poses are centimetres apart, a compensated
  command differs from the nominal one by hundredths of a degree at least, an encoder read-back
  by thousandths), the cycle counted in file order.

Units: files in deg and mm; quaternions w, x, y, z.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import torch

from armcal.errors import DataError
from armcal.geometry.rotations import matrix_to_quat
from armcal.iso9283.evaluation import COMMAND_COLUMNS, POSITION_COLUMNS, QUAT_CMD_COLUMNS, QUAT_COLUMNS
from armcal.iso9283.program import JOINT_COLUMNS, check_program

__all__ = ["JOINT_MATCH_DEG", "read_program", "cycles_from_measurements"]

JOINT_MATCH_DEG = 0.005
"""A measured row belongs to a program pose when every joint is within this (deg) of its command."""


def read_program(path) -> pd.DataFrame:
    """The checked table (:func:`~armcal.iso9283.program.check_program`) of a program file
    (``.csv`` / ``.txt`` / ``.parquet`` / ``.pq``); DataError naming the file when it cannot be used."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found (expected the ISO 9283 program that armcal iso9283 program wrote)")
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".txt", ".parquet", ".pq"):
        raise DataError(f"{path}: unsupported file type {path.suffix!r}; expected .csv, .txt, .parquet or .pq")
    try:
        df = pd.read_parquet(path) if suffix in (".parquet", ".pq") else pd.read_csv(path, skipinitialspace=True, dtype={"pose": str, "command": str})
    except Exception as exc:  # pandas / pyarrow raise several types for damaged files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise DataError(f"{path}: cannot read the table ({type(exc).__name__}: {first})") from None
    df.columns = [str(c).strip() for c in df.columns]
    return check_program(df, str(path))


def _pair_by_labels(meas, program: pd.DataFrame, source: str) -> np.ndarray:
    """(N,) the program row of each measured row, by its pose / cycle (/ command) columns."""
    ex = meas.extra
    command = ex["command"].astype(str).to_numpy() if "command" in ex.columns else np.full(meas.n, "nominal", dtype=object)
    cycle = pd.to_numeric(ex["cycle"], errors="coerce").to_numpy()
    if not np.isfinite(cycle).all():
        r = int(np.flatnonzero(~np.isfinite(cycle))[0])
        raise DataError(f"{source}: row {meas.file_row(r)}: cycle is {ex['cycle'].iloc[r]!r}; expected a cycle number")
    index = {(c, p, int(k)): i for i, (c, p, k) in enumerate(zip(program["command"], program["pose"], program["cycle"]))}
    rows = np.empty(meas.n, dtype=np.int64)
    for i, key in enumerate(zip(command, ex["pose"].astype(str), cycle.astype(int))):
        if key not in index:
            raise DataError(f"{source}: row {meas.file_row(i)}: {key[0]} pose {key[1]} cycle {key[2]} is not in the program")
        rows[i] = index[key]
    far = np.abs(np.degrees(meas.q) - program[list(JOINT_COLUMNS)].to_numpy()[rows]).max(axis=1)
    if (far > JOINT_MATCH_DEG).any():
        r = int(np.flatnonzero(far > JOINT_MATCH_DEG)[0])
        raise DataError(f"{source}: row {meas.file_row(r)}: its joints differ from the program's {command[r]} pose {ex['pose'].iloc[r]} by {far[r]:.3g} deg "
                        f"(more than {JOINT_MATCH_DEG:g}); the rows and the program do not belong together")
    return rows


def _pair_by_joints(meas, program: pd.DataFrame, source: str) -> np.ndarray:
    """(N,) the program row of each measured row, by its joints; the cycle counted in file order."""
    first = program.drop_duplicates(["command", "pose"])
    qp = first[list(JOINT_COLUMNS)].to_numpy()
    d = np.abs(np.degrees(meas.q)[:, None, :] - qp[None]).max(axis=2)  # (N, poses) deg
    near = d.argmin(axis=1)
    far = d[np.arange(meas.n), near]
    if (far > JOINT_MATCH_DEG).any():
        r = int(np.flatnonzero(far > JOINT_MATCH_DEG)[0])
        raise DataError(f"{source}: row {meas.file_row(r)}: its joints match no pose of the program (the nearest, {first['command'].iloc[near[r]]} "
                        f"{first['pose'].iloc[near[r]]}, is {far[r]:.3g} deg away; at most {JOINT_MATCH_DEG:g}); give the rows pose and cycle columns, "
                        f"or measure the program's joints; {int((far > JOINT_MATCH_DEG).sum())} row(s) affected")
    index = {(c, p, int(k)): i for i, (c, p, k) in enumerate(zip(program["command"], program["pose"], program["cycle"]))}
    seen: dict = {}
    rows = np.empty(meas.n, dtype=np.int64)
    for i, k in enumerate(near):
        key = (first["command"].iloc[k], first["pose"].iloc[k])
        seen[key] = seen.get(key, 0) + 1
        if (*key, seen[key]) not in index:
            raise DataError(f"{source}: row {meas.file_row(i)}: {key[0]} pose {key[1]} is measured more often ({seen[key]}) than the program's cycles")
        rows[i] = index[(*key, seen[key])]
    return rows


def cycles_from_measurements(meas, program: pd.DataFrame, source: str | None = None) -> pd.DataFrame:
    """The cycles table (:func:`~armcal.iso9283.evaluation.check_cycles`) of a measured campaign
    (:class:`~armcal.data.Measurements`, tracker frame) of a program (its checked table).

    Returns:
        Columns ``command, pose, cycle, session``, the program's commanded ``x_cmd…`` (and
        ``qw_cmd…`` when the campaign has orientation) in the robot base frame and the attained
        ``x, y, z`` (``qw…qz``) as measured; evaluate with ``iso9283_report(df, frames)``, the
        frames mapping the tracker frame into the robot base frame.
    """
    source = meas.source if source is None else source
    ex = meas.extra
    labelled = ex is not None and "pose" in ex.columns and "cycle" in ex.columns
    rows = _pair_by_labels(meas, program, source) if labelled else _pair_by_joints(meas, program, source)
    p = program.iloc[rows].reset_index(drop=True)
    cols = {"command": p["command"].to_numpy(dtype=object), "pose": p["pose"].to_numpy(dtype=object), "cycle": p["cycle"].astype(int).to_numpy(),
            "session": np.asarray(meas.session, dtype=object)}
    cols |= {c: p[c].to_numpy() for c in COMMAND_COLUMNS}
    if meas.rotation is not None:
        cols |= {c: p[c].to_numpy() for c in QUAT_CMD_COLUMNS}
    cols |= {c: meas.position[:, i] for i, c in enumerate(POSITION_COLUMNS)}
    if meas.rotation is not None:
        quat = matrix_to_quat(torch.as_tensor(meas.rotation)).numpy()
        cols |= {c: quat[:, i] for i, c in enumerate(QUAT_COLUMNS)}
    return pd.DataFrame(cols)
