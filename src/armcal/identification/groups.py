"""Tracker stations and probe mounts found in a campaign, never assumed: contiguous blocks of
rows that do not share one base frame (a station) or one tool frame (a mount).

A campaign pools its rows by ``session`` (one base frame each) and ``target`` (one tool frame
each). Two tracker stations, or two probe mounts, pooled under one label cannot be fitted by
one frame: the fit rejects many rows or leaves residuals far beyond an arm's, and a model
written from it is wrong. :func:`find_groups` looks for the change points inside each
(session, target) group, in file order:

1. the group's LM skeleton (kinematics and frames, every row) is fitted once; its kinematics
   are the skeleton the next step registers frames on;
2. the rows are cut into blocks (at time-stamp gaps, where the rows carry ``time``, and every
   ``block`` rows); each block's base and tool frames are registered on that skeleton, and
   every edge between two blocks scored by how much worse each block is predicted by the
   other's frames than by its own (the *jump*; a station or mount change gives tens to
   thousands, the same frames about 1–3);
3. at the largest jump the row of the change is found: the rows around the edge go to the
   side whose frames (fitted away from the edge) predict them better, and the cut is the row
   that misplaces the fewest;
4. the cut is kept where an LM fit with the two sides labelled apart leaves at most half the
   RMS of the pooled one; then each side is searched again (up to ``max_groups``);
5. what differs is decided by fitting the groups as sessions (own base, shared tool) and as
   targets (own tool, shared base): the better fit names it a station or a mount, and the
   frames give how far apart they are (mm, deg).

Changes are found between contiguous blocks of rows: a station or a mount is a stretch of the
measurement, not rows interleaved with another's (those a fit cannot tell from bad readings).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from armcal.data.measurements import Measurements
from armcal.errors import PoorFitError
from armcal.geometry.rotations import so3_log
from armcal.identification.identify import identify
from armcal.model.geometric import GeometricModel
from armcal.model.robot import Robot

__all__ = ["Change", "GroupFinding", "find_groups", "group_labels", "describe_findings", "JUMP_MIN", "GAIN_MIN"]

JUMP_MIN = 5.0
"""An edge between blocks whose cross-prediction RMS is below this many times the blocks' own
is no change: blocks of one station and mount give 1–3 (different poses see the residual
kinematic errors differently), a 5 mm station move under a 0.05 mm skeleton hundreds."""
GAIN_MIN = 2.0
"""A cut is kept where labelling the sides apart divides the LM fit's RMS by at least this."""
_FIT = {"check_consistency": False, "accept_poor_fit": True, "outliers": "keep", "max_iterations": 40}
_GAP_FACTOR = 10.0  # a time-stamp gap this many times the median step is a candidate edge


@dataclass(frozen=True)
class GroupFinding:
    """The groups found inside one (session, target) group of a campaign.

    Attributes:
        kind: ``"station"`` (the groups need their own base frames) or ``"mount"`` (their own
            tool frames).
        session, target: the labels the rows carried.
        groups: the row indices (0-based, into the campaign) of each group, in file order.
        file_rows: the (first, last) data-file row (1-based) of each group.
        offsets: (mm, deg) between consecutive groups' frames (base frames for stations, tool
            frames for mounts).
        rms_pooled_mm, rms_split_mm: the LM fit's position RMS with the rows pooled and with the
            groups labelled apart.
    """

    kind: str
    session: str
    target: str
    groups: tuple[np.ndarray, ...]
    file_rows: tuple[tuple[int, int], ...]
    offsets: tuple[tuple[float, float], ...]
    rms_pooled_mm: float
    rms_split_mm: float


@dataclass(frozen=True)
class Change:
    """One cut found by the block search: the first row (0-based, in the searched rows) of the
    second side, and the jump at its edge."""

    at: int
    jump: float


def _one_label(meas: Measurements) -> Measurements:
    return replace(meas, session=np.full(meas.n, "g", dtype=object), target=np.full(meas.n, "g", dtype=object), meta=dict(meas.meta))


def _errors(model: GeometricModel, meas: Measurements, omega: float | None) -> np.ndarray:
    """(N,) per-row error of ``meas`` under ``model`` (mm; the orientation error enters as
    ``sqrt(ω)·angle``, as in the identification's cost)."""
    P, R = model.pose(meas.q, meas.session, meas.target)
    e = np.linalg.norm(np.asarray(P) - meas.position, axis=1) ** 2
    if meas.rotation is not None and R is not None and omega:
        import torch

        rel = torch.as_tensor(np.asarray(meas.rotation) @ np.swapaxes(np.asarray(R), 1, 2))
        e = e + omega * torch.linalg.vector_norm(so3_log(rel), dim=-1).numpy() ** 2
    return np.sqrt(e)


def _frames(meas: Measurements, skeleton: GeometricModel) -> tuple[GeometricModel, float | None]:
    res = identify(meas, skeleton, "frames", _FIT)
    return res.model, res.orientation_weight


def _lm(meas: Measurements, robot: Robot):
    """The LM fit with every row kept: rejecting outliers would hide a mount or a station
    behind the rows it rejects."""
    return identify(meas, robot, "lm", _FIT)


def _apart(meas: Measurements, robot: Robot, label: np.ndarray, kind: str):
    """The LM fit with the rows' groups ``label`` apart: as sessions (``kind`` "station": own
    base frames, one tool) or as targets ("mount": own tool frames, one base)."""
    one = np.full(meas.n, "g", dtype=object)
    session, target = (label, one) if kind == "station" else (one, label)
    return identify(replace(meas, session=session, target=target, meta=dict(meas.meta)), robot, "lm", _FIT)


def _edges(n: int, block: int, time: np.ndarray | None) -> np.ndarray:
    """Block edges (0-based first rows of blocks, without 0 and n): every ``block`` rows, and
    the time-stamp gaps that are ``_GAP_FACTOR`` times the median step."""
    edges = set(range(block, n - block // 2, block))
    if time is not None and n > 2:
        dt = np.diff(time)
        med = np.median(dt[dt > 0]) if np.any(dt > 0) else 0.0
        if med > 0:
            gaps = np.flatnonzero(dt > _GAP_FACTOR * med) + 1
            edges = {e for e in edges if np.min(np.abs(gaps - e), initial=n) > block // 2} | set(int(g) for g in gaps)
    return np.asarray(sorted(e for e in edges if 0 < e < n), dtype=int)


def _best_change(meas: Measurements, skeleton: GeometricModel, block: int, time: np.ndarray | None) -> Change | None:
    """The strongest change inside ``meas`` (rows in file order, one label), or None."""
    n = meas.n
    edges = _edges(n, block, time)
    if not len(edges):
        return None
    bounds = np.r_[0, edges, n]
    blocks = [np.arange(a, b) for a, b in zip(bounds[:-1], bounds[1:])]
    if min(len(b) for b in blocks) < 8:
        return None
    fits = [_frames(meas.subset(b), skeleton) for b in blocks]
    # the typical block's own RMS: a block that holds the change fits badly by itself
    own = 1e-3 + float(np.median([np.sqrt(np.mean(_errors(m, meas.subset(b), w) ** 2)) for (m, w), b in zip(fits, blocks)]))
    jumps = []
    for k in range(len(blocks) - 1):
        a, b = meas.subset(blocks[k]), meas.subset(blocks[k + 1])
        ab = np.sqrt(np.mean(_errors(fits[k][0], b, fits[k][1]) ** 2))
        ba = np.sqrt(np.mean(_errors(fits[k + 1][0], a, fits[k + 1][1]) ** 2))
        jumps.append(min(ab, ba) / own)
    k = int(np.argmax(jumps))
    if jumps[k] < JUMP_MIN:
        return None
    return Change(_cut_row(meas, skeleton, blocks, k), float(jumps[k]))


def _cut_row(meas: Measurements, skeleton: GeometricModel, blocks: list[np.ndarray], k: int) -> int:
    """The row (0-based) where the second side starts, near the edge after block ``k``: the two
    blocks beside the edge go to the side whose frames (fitted on the rest of each side) predict
    them better; the cut misplaces the fewest."""
    left = np.concatenate(blocks[: k]) if k > 0 else blocks[k][: len(blocks[k]) // 2]
    right = np.concatenate(blocks[k + 2:]) if k + 2 < len(blocks) else blocks[k + 1][len(blocks[k + 1]) // 2:]
    (ml, wl), (mr, wr) = _frames(meas.subset(left), skeleton), _frames(meas.subset(right), skeleton)
    zone = np.r_[blocks[k], blocks[k + 1]]
    sub = meas.subset(zone)
    prefer_right = _errors(mr, sub, wr) < _errors(ml, sub, wl)
    # misplaced(c): rows before c that prefer the right side plus rows from c on that prefer the left
    wrong = np.r_[0, np.cumsum(prefer_right)] + np.r_[np.cumsum((~prefer_right)[::-1])[::-1], 0]
    return int(zone[0] + np.argmin(wrong))


def _rms(res) -> float:
    return float(res.rms_position_mm)


def _segments(meas: Measurements, robot: Robot, time: np.ndarray | None, max_groups: int) -> list[np.ndarray]:
    """Row indices (into ``meas``) of each contiguous group found, in file order. The frames
    are registered on the nominal kinematics until a cut is kept, then on the kinematics of
    the LM fit with the sides apart (a pooled fit's are bent by the very change looked for)."""
    skeleton = GeometricModel.nominal(robot, ["g"], ["g"])
    segments = [np.arange(meas.n)]
    todo = [0]
    while todo and len(segments) < max_groups:
        i = todo.pop(0)
        rows = segments[i]
        if len(rows) < 40:
            continue
        sub = meas.subset(rows)
        block = max(20, math.ceil(len(rows) / 30))
        change = _best_change(sub, skeleton, block, None if time is None else time[rows])
        if change is None or change.at < 10 or len(rows) - change.at < 10:
            continue
        a, b = rows[: change.at], rows[change.at:]
        label = np.where(np.arange(len(rows)) < change.at, "a", "b").astype(object)
        apart = min((_apart(sub, robot, label, kind) for kind in ("station", "mount")), key=_rms)
        if _rms(_lm(sub, robot)) < GAIN_MIN * _rms(apart):
            continue
        m = apart.model
        skeleton = GeometricModel(m.robot, {"g": next(iter(m.bases.values()))}, {"g": next(iter(m.tools.values()))})
        segments[i: i + 1] = [a, b]
        todo = [j + (1 if j > i else 0) for j in todo] + [i, i + 1]
    return segments


def _relative(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """(mm, deg) of ``A⁻¹·B``: how far apart two frames are."""
    import torch

    rel = np.linalg.inv(A) @ B
    angle = float(torch.linalg.vector_norm(so3_log(torch.as_tensor(rel[:3, :3]))))
    return float(np.linalg.norm(rel[:3, 3])), math.degrees(angle)


def _classify(meas: Measurements, robot: Robot, segments: list[np.ndarray]) -> tuple[str, tuple, float]:
    """Station or mount, the offsets between consecutive groups' frames, and the split fit's RMS."""
    label = np.empty(meas.n, dtype=object)
    for k, rows in enumerate(segments):
        label[rows] = f"g{k + 1}"
    as_station, as_mount = _apart(meas, robot, label, "station"), _apart(meas, robot, label, "mount")
    if _rms(as_station) <= _rms(as_mount):
        frames, kind, res = as_station.model.bases, "station", as_station
        # base frames T_meas_base: a station move X gives B_b = X·B_a, so compare B_b·B_a⁻¹
        offsets = tuple(_relative(np.linalg.inv(frames[f"g{k}"]), np.linalg.inv(frames[f"g{k + 1}"])) for k in range(1, len(segments)))
    else:
        frames, kind, res = as_mount.model.tools, "mount", as_mount
        offsets = tuple(_relative(frames[f"g{k}"], frames[f"g{k + 1}"]) for k in range(1, len(segments)))
    return kind, offsets, _rms(res)


def _seconds(meas: Measurements) -> np.ndarray | None:
    """(N,) the rows' time stamps in s (the ``time`` column), or None."""
    if meas.extra is None or "time" not in meas.extra.columns:
        return None
    t = pd.to_datetime(meas.extra["time"], errors="coerce")
    if t.isna().any():
        return None
    return (t - t.iloc[0]).dt.total_seconds().to_numpy()


def find_groups(meas: Measurements, robot: Robot, *, max_groups: int = 6) -> list[GroupFinding]:
    """The stations and mounts pooled under one label in ``meas`` (see the module docstring):
    one :class:`GroupFinding` per (session, target) group whose rows split, none where every
    group fits one base and one tool frame."""
    found = []
    time = _seconds(meas)
    for s, t in dict.fromkeys(zip(meas.session.tolist(), meas.target.tolist())):
        idx = np.flatnonzero((meas.session == s) & (meas.target == t))
        if len(idx) < 40:
            continue
        sub = _one_label(meas.subset(idx))
        try:
            pooled = _lm(sub, robot)
        except PoorFitError:
            continue
        segments = _segments(sub, robot, None if time is None else time[idx], max_groups)
        if len(segments) < 2:
            continue
        kind, offsets, rms_split = _classify(sub, robot, segments)
        groups = tuple(idx[g] for g in segments)
        rows = tuple((meas.file_row(int(g[0])), meas.file_row(int(g[-1]))) for g in groups)
        found.append(GroupFinding(kind, s, t, groups, rows, offsets, _rms(pooled), rms_split))
    return found


def group_labels(meas: Measurements, findings: list[GroupFinding]) -> tuple[np.ndarray, np.ndarray]:
    """(session, target) labels with each finding's groups labelled apart: a station's groups
    become sessions ``<session>-1``, ``<session>-2`` …, a mount's targets ``<target>-1`` …"""
    session, target = meas.session.copy(), meas.target.copy()
    for f in findings:
        for k, rows in enumerate(f.groups, start=1):
            if f.kind == "station":
                session[rows] = f"{f.session}-{k}"
            else:
                target[rows] = f"{f.target}-{k}"
    return session, target


def describe_findings(findings: list[GroupFinding]) -> str:
    """One sentence per finding: ``rows 1–300 and 301–2800 look like two tracker stations,
    89.0 mm and 1.00° apart``."""
    words = {2: "two", 3: "three", 4: "four", 5: "five", 6: "six"}
    out = []
    for f in findings:
        spans = [f"{a}–{b}" for a, b in f.file_rows]
        rows = ", ".join(spans[:-1]) + " and " + spans[-1]
        what = "tracker stations" if f.kind == "station" else "probe mounts"
        apart = "; ".join(f"{mm:.1f} mm and {deg:.2f}° apart" for mm, deg in f.offsets)
        where = "" if (f.session, f.target) == ("default", "default") else f" (session {f.session}, target {f.target})"
        out.append(f"rows {rows}{where} look like {words.get(len(f.groups), len(f.groups))} {what}, {apart} "
                   f"(position RMS {f.rms_pooled_mm:.3g} mm pooled, {f.rms_split_mm:.3g} mm apart)")
    return "; ".join(out)
